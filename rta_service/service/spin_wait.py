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

Every filter and team query of the service is decided on that one thread, so its end would be
fail-silent: the token, the status and the streams stay up while no filter query is answered.
:class:`HotDecider` therefore supervises it: a thread that ends by anything but the transport's own
close (a receive error, an exception out of a handler, the channel closed while the service runs)
gets a newly declared queryable and starts again, at most :data:`RESTARTS` times within
:data:`RESTART_WINDOW_S` (a log line each); past that it gives up (``give_up``: the transport
leaves the replica election, withdrawing its tokens, so a standby takes over) and reports itself
unhealthy in the status (docs/operations.md, "When the deciding thread fails").
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections import deque
from typing import Any, Callable

log = logging.getLogger("rta_service.service")

# What zenoh-python 1.x's channel handler raises (a ``zenoh.ZError``) from ``try_recv`` and ``recv`` once
# its channel is closed and drained: its queryable undeclared, or its session closed (the channel
# library's "disconnected" error; tests/test_low_latency.py pins it to the installed zenoh)
CLOSED_MESSAGE = "channel is empty and closed"
# How often the deciding thread is restarted within RESTART_WINDOW_S before the replica gives up: a
# transient receive error is ridden over; one that comes back at once (a broken session) is not
# retried for ever, and the replica hands over to a standby
RESTARTS = 3
RESTART_WINDOW_S = 60.0


def channel_closed(exc: BaseException) -> bool:
    """Whether a receive error says the channel is closed: the one way the thread is meant to end."""
    return str(exc) == CLOSED_MESSAGE


def _log_error(message: str, exc: BaseException) -> None:
    """``message`` and ``exc`` with its traceback, as text: a record that kept the traceback itself
    (``exc_info``; e.g. a handler that buffers records) would keep its frames, and they the channel
    and the queries in it (see :class:`HotDecider`)."""
    log.error("%s\n%s", message, "".join(traceback.format_exception(exc)).rstrip())


DROP_MAX = 1 << 16  # queries taken out of an undeclared channel at most (it holds far fewer)


def _drop_queued(queryable: Any) -> int:
    """Take the queries still queued in an undeclared queryable's channel and drop them, so that each
    ends now (its client's empty reply set) instead of at its timeout; best effort (a broken channel
    may refuse): how many."""
    n = 0
    try:
        try_recv = queryable.handler.try_recv
        while n < DROP_MAX and try_recv() is not None:  # the query is dropped at once: its final reply goes
            n += 1
    except BaseException:  # noqa: BLE001 - closed (the usual end here) or broken: what is left goes with it
        pass
    if n:
        log.warning("hot filter thread: %d queries left in the old channel ended unanswered", n)
    return n


def serve_hot(queryable: Any, handle: Callable[[Any], None], spin_s: float) -> BaseException | None:
    """Hand every query of ``queryable`` (a FIFO-channel one) to ``handle``, in arrival order,
    busy-polling for up to ``spin_s`` after each before blocking. Returns None once the queryable is
    undeclared or its session closed (its channel closed: quietly, whether the thread was spinning
    or blocked); any other receive error is logged and returned (receiving is then broken: going on
    would log it at every turn; :class:`HotDecider` restarts it). ``handle`` catches everything
    itself (no exception leaves a Zenoh callback), so one bad query never ends the loop; what still
    escapes it (a pyo3 panic is a BaseException) ends the loop as a receive error does."""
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
        except BaseException as exc:  # noqa: BLE001 - zenoh.ZError, whose closed case is the normal end
            if channel_closed(exc):
                return None
            _log_error("hot filter thread: receiving a query failed", exc)
            return exc
        try:
            handle(query)
        except Exception as exc:  # noqa: BLE001 - the handlers catch their own; this is the last guard
            _log_error("hot filter thread: a query's handler failed", exc)
        # dropped now, not at the next query: Zenoh sends the query's final reply (the client's get
        # returns) only once the last reference to it is gone
        del query


class HotDecider:
    """The deciding thread's loop under supervision (the ``rta-decide`` thread's target: :meth:`run`).

    ``queryable`` is the first FIFO queryable; ``redeclare(old)`` undeclares the ``old`` one and
    declares a new one (None: the transport is closing); ``closing()`` says whether the transport
    is closing (a closed channel is then the normal end); ``give_up(error)`` is called once, on this
    thread, when the restarts are spent (or a new queryable cannot be declared): it undeclares the
    queryable. :meth:`describe` is the status' view.

    No queryable is kept past its restart: the queries left in its channel end (Zenoh's final reply,
    no answer: the client's empty reply set at once) only once they and the channel are dropped,
    so the first one is not a thread argument (``Thread`` holds those until the thread ends), the
    queries still queued are taken out and dropped, and no traceback is kept (its frames hold the
    channel: the error keeps none, and the log records get it as text).
    """

    def __init__(self, queryable: Any, redeclare: Callable[[Any], Any], handle: Callable[[Any], None], spin_s: float, *,
                 closing: Callable[[], bool], give_up: Callable[[BaseException], None],
                 restarts: int = RESTARTS, window_s: float = RESTART_WINDOW_S, clock: Callable[[], float] = time.monotonic):
        self._first = queryable
        self.redeclare, self.handle, self.spin_s = redeclare, handle, float(spin_s)
        self.closing, self.give_up = closing, give_up
        self.max_restarts, self.window_s, self.clock = int(restarts), float(window_s), clock
        self._recent: deque = deque()  # the times of the restarts within the window
        self._lock = threading.Lock()
        self.restarts = 0  # over the thread's life
        self.last_error: str | None = None
        self.healthy = True

    def run(self) -> None:
        queryable, self._first = self._first, None
        while queryable is not None:
            error = self._serve(queryable)
            queryable = None if self.closing() else self._restart(queryable, error)

    def _serve(self, queryable: Any) -> BaseException | None:
        """:func:`serve_hot` until it ends: None (its channel closed) or the error, without traceback
        (its frames held the channel, and a panic's query; kept in our frame, a cycle until the GC)."""
        try:
            error = serve_hot(queryable, self.handle, self.spin_s)
        except BaseException as exc:  # noqa: BLE001 - what serve_hot let through (a handler's panic)
            _log_error("hot filter thread: ended by an exception", exc)
            error = exc
        if error is not None:
            traceback.clear_frames(error.__traceback__)
            error = error.with_traceback(None)
        return error

    def _restart(self, queryable: Any, error: BaseException | None) -> Any:
        """The queryable to go on with, the old one's queued queries dropped; None: given up or closing."""
        if error is None:  # closed, but not by us: no query would be received again
            error = RuntimeError("the filter queryable's channel closed while the service was running")
            log.error("hot filter thread: %s", error)
        if not self._may_restart(error):
            self._fail(error, f"{self.max_restarts} restarts within {self.window_s:g} s are spent")
            _drop_queued(queryable)  # undeclared by give_up
            return None
        log.warning("hot filter thread: restarting with a new queryable (restart %d, %d within %g s allowed)",
                    self.restarts, self.max_restarts, self.window_s)
        try:
            new = self.redeclare(queryable)
        except BaseException as exc:  # noqa: BLE001 - the session cannot declare: nothing to restart on
            _log_error("hot filter thread: declaring a new queryable failed", exc)
            self._fail(exc.with_traceback(None), "no new queryable could be declared")
            new = None
        _drop_queued(queryable)  # undeclared now: nothing more comes into it
        return new  # None also when the transport began closing meanwhile

    def _may_restart(self, error: BaseException) -> bool:
        now = self.clock()
        with self._lock:
            self.last_error = f"{type(error).__name__}: {error}"
            while self._recent and now - self._recent[0] > self.window_s:
                self._recent.popleft()
            if len(self._recent) >= self.max_restarts:
                return False
            self._recent.append(now)
            self.restarts += 1
            return True

    def _fail(self, error: BaseException, why: str) -> None:
        with self._lock:
            self.healthy = False
        log.error("hot filter thread: gives up (%s); this replica decides no filter query any more: it leaves "
                  "the replica election (a standby takes over) and its status reports healthy: false", why)
        self.give_up(error)

    def describe(self) -> dict:
        """The status' fields: ``healthy``, ``decide_restarts``, ``decide_error``."""
        with self._lock:
            return {"healthy": self.healthy, "decide_restarts": self.restarts, "decide_error": self.last_error}

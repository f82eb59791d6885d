"""One served agent: its filter, its seq/t bookkeeping and its counters.

The :class:`ServiceHost` keeps one :class:`AgentRuntime` per served agent.
Everything here is guarded by the runtime's ``lock`` (the host takes it
around a decision); nothing here knows about a transport.
"""

from __future__ import annotations

import array
import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rta_service.service import protocol as P

LATENCY_WINDOW = 8192  # the status' latency percentiles are over the last this many requests


class LatencyWindow:
    """The last ``size`` latencies (µs) of an agent, in a ring of float64 allocated (and touched)
    when the agent is built: an append allocates nothing and keeps no object. (A deque of Python
    floats grew by ~0.25 MB per agent while it filled, 82 s at 100 Hz, which was most of the RSS
    slope of a soak.) Appends happen under the agent's lock; a status read meanwhile sees every
    value written so far, in no particular order (percentiles and max need none)."""

    __slots__ = ("_buf", "_size", "_next", "_n")

    def __init__(self, size: int = LATENCY_WINDOW):
        self._buf = array.array("d", bytes(8 * size))
        self._size, self._next, self._n = size, 0, 0

    def append(self, value: float) -> None:
        i = self._next
        self._buf[i] = value
        self._next = i + 1 if i + 1 < self._size else 0
        if self._n < self._size:
            self._n += 1

    def clear(self) -> None:
        self._next = self._n = 0

    def __len__(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        """A copy of the values held (the first ``len`` slots: the ring fills from slot 0)."""
        return np.frombuffer(self._buf, dtype=np.float64, count=self._n).copy()


@dataclass
class AgentRuntime:
    name: str
    rta: Any  # the agent's filter object (Scenario.make_filter)
    deadline: float  # s: the age of the agent's own state part beyond which the watchdog fires
    lock: threading.Lock = field(default_factory=threading.Lock)
    last_seq: int | None = None
    last_t: float | None = None
    last_accepted_at: float | None = None  # monotonic s when the last request was accepted
    last_payload: bytes | None = None
    last_reply: dict | None = None
    requests: int = 0
    interventions: int = 0
    fallbacks: int = 0
    errors: int = 0
    watchdog: int = 0
    stale_state: int = 0
    safe_published: int = 0
    latencies: LatencyWindow = field(default_factory=LatencyWindow)
    error_codes: collections.Counter = field(default_factory=collections.Counter)

    # ---------------------------------------------------------------- seq / t rules
    def replay_or_check(self, seq: int, t: float, payload: bytes | None, now: float | None = None) -> dict | None:
        """The sequence and time rules of a request (docs/protocol.md, "Filter request / reply").

        Returns the last reply when this is an identical retry of the last accepted request
        (same seq, same payload: it is answered again, not filtered twice), None when the
        request may be filtered; raises ``seq_regression`` (seq not after the last accepted
        one), ``time_regression`` (t older than the last accepted one) or ``out_of_range``
        (t too far ahead, :func:`check_time`). A refused request changes nothing here.
        """
        if self.last_seq is not None:
            if seq == self.last_seq and payload is not None and payload == self.last_payload and self.last_reply is not None:
                return self.last_reply
            if seq <= self.last_seq:
                raise P.ProtocolError(P.E_SEQ, f"seq {seq} is not after the last accepted seq {self.last_seq}")
        if self.last_t is not None:
            now = time.monotonic() if now is None else now
            check_time(t, self.last_t, now - self.last_accepted_at, "accepted t")
        return None

    def accept(self, seq: int, t: float, payload: bytes | None, now: float | None = None) -> None:
        """Record an accepted request: the next one must come after it."""
        self.last_seq, self.last_t, self.last_payload = seq, t, payload
        self.last_accepted_at = time.monotonic() if now is None else now

    def reset(self):
        """The filter's own state and the seq/t bookkeeping (the counters stay)."""
        self.rta.reset()
        self.last_seq = self.last_t = self.last_payload = self.last_reply = self.last_accepted_at = None

    def clear_counters(self):
        self.requests = self.interventions = self.fallbacks = self.errors = 0
        self.latencies.clear()
        self.error_codes.clear()

    def count_error(self, code: str):
        self.errors += 1
        self.error_codes[code] += 1

    def counters(self) -> dict:
        lat = self.latencies.values()
        if lat.size:
            p50, p90, p99 = np.percentile(lat, [50, 90, 99])
            latency = {"n": int(lat.size), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(lat.max())}
        else:
            latency = {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}
        return {
            "requests": self.requests,
            "interventions": self.interventions,
            "fallbacks": self.fallbacks,
            "errors": self.errors,
            "error_codes": dict(self.error_codes),
            "watchdog": self.watchdog,
            "stale_state": self.stale_state,
            "safe_published": self.safe_published,
            "latency_us": latency,
        }


def check_time(t: float, last_t: float, elapsed: float, what: str) -> None:
    """The time rule shared by requests, desired commands and state parts: ``t`` is not older than
    ``last_t`` (``time_regression``) and not more than ``T_STEP_MAX`` plus ``elapsed`` (service
    seconds since ``last_t`` was accepted) ahead of it (``out_of_range``). The second half bounds
    what one accepted message can do to the ones after it: a sender whose clock runs at the
    service's pace is never refused for a pause, and a stray far-future ``t`` is refused
    instead of becoming the floor every later message regresses against."""
    if t < last_t:
        raise P.ProtocolError(P.E_TIME, f"t {t} is older than the last {what} {last_t}")
    limit = last_t + P.T_STEP_MAX + max(elapsed, 0.0)
    if t > limit:
        raise P.ProtocolError(P.E_RANGE, f"t {t} is more than {P.T_STEP_MAX:g} s plus the {max(elapsed, 0.0):.3f} s "
                                         f"elapsed ahead of the last {what} {last_t}")

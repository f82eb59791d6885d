"""How old a telemetry sample is, from the vehicle's own sample time as well as its arrival (pure, no I/O).

A ``LOCAL_POSITION_NED`` that arrives now may be old: held in a radio's or a
router's queue, duplicated by a mesh, replayed. Judged by its arrival alone it
would be taken as fresh state and a setpoint decided against a position the
vehicle left long ago. :class:`SampleClock` judges each sample by its
``time_boot_ms`` too:

* **order**: a sample not newer than the newest taken (a duplicate, or one that
  was overtaken) is not taken at all (:meth:`SampleClock.take` returns None):
  the state keeps the newer sample and that sample's age;
* **lateness**: the link's delay is estimated as the least ``arrival − t_vehicle``
  over the last ``window`` s of samples; a sample that came later than that by
  ``L`` s is taken as ``L`` s old on arrival (its time is ``arrival − L``), so a
  sample delayed past the state timeout is stale the moment it arrives. (A delay
  that every sample shares cannot be seen from one direction of one link; only
  extra delay can.)
* **restart**: the vehicle's clock going back (a reboot) starts a new timeline
  only after no sample was taken for ``restart_gap`` s (the state was stale and
  the bridge held all that time) **and** the new timeline has advanced by
  ``confirm`` s on both clocks: a lone replayed or a burst of old samples never
  qualifies.

* **wrap**: ``time_boot_ms`` is a 32-bit counter (it wraps after 49.7 days); a sample
  just past the wrap (the newest within 10 minutes before it, this one within 10 minutes
  after) continues the timeline.

Times are seconds of the caller's monotonic clock.
"""

from __future__ import annotations

import collections
import math

WRAP_MS = 1 << 32  # time_boot_ms is a uint32
NEAR_WRAP_MS = 600_000  # within 10 minutes of the wrap on both sides: the counter wrapped, not the vehicle rebooted


class SampleClock:
    """Takes or rejects each sample of one stream by its vehicle time; see the module docstring."""

    def __init__(self, window: float = 30.0, restart_gap: float = 1.0, confirm: float = 0.2):
        self.window = float(window)
        self.restart_gap = float(restart_gap)
        self.confirm = float(confirm)
        self.newest_ms: int | None = None  # vehicle time of the newest sample taken
        self._taken_at = -math.inf  # arrival of the newest sample taken
        self._offsets: collections.deque = collections.deque()  # (arrival, offset), offsets increasing: window minimum
        self._pending: tuple[int, float, int, float] | None = None  # a new timeline: first (ms, arrival), last (ms, arrival)
        self._wraps = 0  # how often the uint32 counter wrapped in this timeline
        self.rejected = 0  # duplicates, out-of-order and unconfirmed restarts
        self.late = 0  # samples taken as older than their arrival by more than 1 ms

    def _restart(self, ms: int, arrival: float) -> bool:
        """Whether a sample from an earlier vehicle time starts a confirmed new timeline."""
        if arrival - self._taken_at < self.restart_gap:
            self._pending = None
            return False
        p = self._pending
        if p is None or ms <= p[2]:
            self._pending = (ms, arrival, ms, arrival)
            return False
        self._pending = (p[0], p[1], ms, arrival)
        if (ms - p[0]) * 1e-3 >= self.confirm and arrival - p[1] >= self.confirm:
            self._pending = None
            self._offsets.clear()
            return True
        return False

    def take(self, time_boot_ms: int, arrival: float) -> float | None:
        """The sample's time on the caller's clock (``arrival`` less its lateness), or None: not taken."""
        raw = int(time_boot_ms)
        newest = self.newest_ms
        if newest is not None and newest % WRAP_MS >= WRAP_MS - NEAR_WRAP_MS and raw < NEAR_WRAP_MS \
                and newest // WRAP_MS == self._wraps:
            self._wraps += 1
        wraps = self._wraps
        if wraps and raw >= WRAP_MS - NEAR_WRAP_MS and newest is not None and newest % WRAP_MS < NEAR_WRAP_MS:
            wraps -= 1  # a sample from just before the wrap, arriving after it: older, not 49 days newer
        ms = raw + wraps * WRAP_MS
        if newest is not None and ms <= newest and not self._restart(ms, arrival):
            self.rejected += 1
            return None
        self._pending = None
        offset = arrival - ms * 1e-3
        q = self._offsets
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((arrival, offset))
        while q[0][0] < arrival - self.window:
            q.popleft()
        lateness = offset - q[0][1]
        if lateness > 1e-3:
            self.late += 1
        self.newest_ms, self._taken_at = ms, arrival
        return arrival - lateness

"""Streaming mode: assembling the full state from per-agent parts, and the watchdog.

Each agent publishes its own part of the state (``Scenario.agent_slices``)
and, optionally, the shared entries (``Scenario.shared_slice``, e.g.
θ_sun); the :class:`StateAssembler` keeps the latest part of each, stamped
with the (monotonic) time it arrived. The parts are each agent's slice (named
by the agent) and the shared entries (``"shared"``, when there are any). A part
is *fresh* while its age is at most its deadline; a decision uses every part
(the filter takes the full state), so every part must be fresh
(:meth:`StateAssembler.stale_parts`). The :class:`Watchdog` thread calls back
for every armed agent whose own part is stale, every period, until fresh state
arrives.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Iterable

import numpy as np

SHARED = "shared"  # the part name of the shared entries


class StateAssembler:
    """Latest full state assembled from parts; thread-safe."""

    def __init__(self, state_dim: int, agent_slices: dict[str, slice], shared: slice, agents: Iterable[str]):
        self.state_dim = state_dim
        self.slices = {a: agent_slices[a] for a in agents}
        self.shared = shared
        self._all_slices = dict(agent_slices)  # include agents this service does not serve
        self._x = np.zeros(state_dim)
        self._have = np.zeros(state_dim, dtype=bool)
        self._arrival: dict[str, float] = {}  # agent -> monotonic arrival time of its own part
        self._part_arrival: dict[str, float] = {}  # part (agent or SHARED) -> monotonic arrival time
        self._t: dict[str, float] = {}  # agent -> sender time stamp of its own part
        self._lock = threading.Lock()
        n_shared = len(range(*shared.indices(state_dim)))
        if n_shared == 0:
            self._have[shared] = True

    def own_dim(self, agent: str) -> int:
        return len(range(*self._all_slices[agent].indices(self.state_dim)))

    @property
    def shared_dim(self) -> int:
        return len(range(*self.shared.indices(self.state_dim)))

    def update(self, agent: str, t: float, x: np.ndarray, shared: np.ndarray | None, now: float | None = None) -> None:
        """Store ``agent``'s part (own-slice length, or a full state from which
        its own slice and the shared entries are taken)."""
        now = time.monotonic() if now is None else now
        sl = self._all_slices[agent]
        with self._lock:
            if x.shape[0] == self.state_dim and self.own_dim(agent) != self.state_dim:
                self._x[sl] = x[sl]
                self._x[self.shared] = x[self.shared]
                self._have[self.shared] = True
                self._part_arrival[SHARED] = now
            else:
                self._x[sl] = x
            self._have[sl] = True
            if shared is not None:
                self._x[self.shared] = shared
                self._have[self.shared] = True
                self._part_arrival[SHARED] = now
            self._arrival[agent] = now
            self._part_arrival[agent] = now
            self._t[agent] = t

    def full_state(self) -> np.ndarray | None:
        """A copy of the assembled state, or None while some entry was never received."""
        with self._lock:
            if not self._have.all():
                return None
            return self._x.copy()

    def latest(self) -> np.ndarray:
        with self._lock:
            return self._x.copy()

    def missing(self) -> list[str]:
        with self._lock:
            out = [a for a, sl in self._all_slices.items() if not self._have[sl].all()]
            if not self._have[self.shared].all():
                out.append("shared")
            return out

    def age(self, agent: str, now: float | None = None) -> float:
        """Seconds since the agent's own part arrived (inf if never)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            a = self._arrival.get(agent)
        return float("inf") if a is None else now - a

    def last_t(self, agent: str) -> float | None:
        with self._lock:
            return self._t.get(agent)

    def forget_times(self, agents: Iterable[str] | None = None) -> None:
        """Forget the sender time stamps of these agents' parts (None: every part), so their next
        state may start a new clock (a reset). The parts and their arrival times stay: freshness
        is the service's clock, not the sender's."""
        with self._lock:
            if agents is None:
                self._t.clear()
            else:
                for a in agents:
                    self._t.pop(a, None)

    def forget_parts(self) -> None:
        """Forget every part (values, arrival times, time stamps), as if none had arrived: a
        replica that starts leading must not decide from parts it received in an earlier term."""
        with self._lock:
            self._x[:] = 0.0
            self._have[:] = False
            if self.shared_dim == 0:
                self._have[self.shared] = True
            self._arrival.clear()
            self._part_arrival.clear()
            self._t.clear()

    def is_fresh(self, agent: str, deadline: float, now: float | None = None) -> bool:
        return self.age(agent, now) <= deadline

    def parts(self) -> list[str]:
        """Every part a decision uses: each agent's slice, then ``"shared"`` (if non-empty)."""
        return list(self._all_slices) + ([SHARED] if self.shared_dim else [])

    def part_age(self, part: str, now: float | None = None) -> float:
        """Seconds since ``part`` (an agent's slice or ``"shared"``) last arrived (inf if never)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            a = self._part_arrival.get(part)
        return float("inf") if a is None else now - a

    def stale_parts(self, deadlines: dict[str, float], now: float | None = None) -> list[str]:
        """The parts older than their deadline (``deadlines[part]``), in :meth:`parts` order."""
        now = time.monotonic() if now is None else now
        return [part for part in self.parts() if self.part_age(part, now) > deadlines[part]]


class Watchdog:
    """Calls ``on_stale(agent, age)`` every ``period`` for each armed agent
    whose own state part is older than its deadline."""

    def __init__(self, assembler: StateAssembler, deadlines: dict[str, float], period: float,
                 on_stale: Callable[[str, float], None]):
        self.assembler = assembler
        self.deadlines = dict(deadlines)
        self.period = float(period)
        self.on_stale = on_stale
        self._armed: set[str] = set()
        self._armed_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rta-watchdog", daemon=True)

    def arm(self, agent: str) -> None:
        """Start watching an agent (on its first stream message)."""
        with self._armed_lock:
            self._armed.add(agent)

    def disarm(self, agent: str) -> None:
        with self._armed_lock:
            self._armed.discard(agent)

    def armed(self) -> set[str]:
        with self._armed_lock:
            return set(self._armed)

    def check(self, now: float | None = None) -> list[str]:
        """One pass (also usable without the thread): the stale armed agents."""
        now = time.monotonic() if now is None else now
        stale = []
        for agent in sorted(self.armed()):
            age = self.assembler.age(agent, now)
            if age > self.deadlines[agent]:
                stale.append(agent)
                try:
                    self.on_stale(agent, age)
                except Exception:  # noqa: BLE001 - the watchdog never dies
                    pass
        return stale

    def _run(self):
        while not self._stop.wait(self.period):
            self.check()

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

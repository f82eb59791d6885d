"""``rta-service`` with the stream path stamped: the service side of ``bench/bridge_profile.py``.

    python bench/bridge_profile_service.py OUT.json serve --config svc.toml --listen tcp/127.0.0.1:PORT

Wraps (in this process only, nothing in the package changes) the transport's stream callback, the
host's ``handle_desired``, the filter call (``ServiceHost.decide``) and the ``safe`` put, and stamps
each desired with ``time.perf_counter()`` (CLOCK_MONOTONIC: the same clock in every process on the
host, so the bridge's stamps and these line up): Zenoh's receiving thread has it (``rx``), the
stream worker takes it (``worker``), the filter starts and ends (``filter0``/``filter1``), the
``safe`` message's encoding starts (``pub0``), its put starts and returns (``put0``/``put1``), the
publish returns (``pub1``). Written to OUT.json at exit (SIGTERM included).

Experiments (environment variables, set by ``bench/bridge_profile.py``'s flags; none is in the package):

* ``RTA_PROFILE_HOT_STREAMS=US`` (``--hot-streams-us``): the state and desired samples go into one
  FIFO-channel subscriber on ``rta/<svc>/*/*`` (remote origin: arrival order kept) drained by one
  thread that busy-polls US µs after each sample before it blocks (the stream analogue of ``spin_us``).
* ``RTA_PROFILE_PREWARM_US=US`` (``--prewarm-us``): the stream worker runs the agent's filter off the
  record (:class:`PreWarm`) US µs before each expected desired, then blocks again.
* ``RTA_PROFILE_SAFE_EXPRESS=1`` (``--safe-express``): the ``safe`` publishers are declared ``express``.
* ``RTA_PROFILE_WARM_SPIN_US=US`` (``--warm-spin-us``): the hot thread of the first, which naps in 1 ms
  steps while a warm-up is pending, warms the filter US µs before the expected desired and busy-polls
  up to 2·US for it (a desired that comes earlier waits up to a nap: an experiment, not a design).
"""

from __future__ import annotations

import atexit
import json
import os
import queue
import sys
import threading
import time
from typing import Callable

import numpy as np

from rta_service.service import host as H
from rta_service.service import zenoh_transport as ZT

clock = time.perf_counter
records: dict[int, dict] = {}
_current: dict = {}


def _stamped_ordered(stream, handle):
    def on_sample(sample):
        stream.put((_timed(handle, clock()), sample))

    return ZT.zenoh.handlers.Callback(on_sample, indirect=False)


def _timed(handle, t_rx):
    def run(sample):
        _current.clear()
        _current.update(rx=t_rx, worker=clock())
        handle(sample)

    return run


_decide = H.ServiceHost.decide


def _stamped_decide(self, rt, seq, x, u_des, dt):
    _current["filter0"] = clock()
    try:
        return _decide(self, rt, seq, x, u_des, dt)
    finally:
        _current["filter1"] = clock()


_publish = H.ServiceHost._publish_safe
_outlet_publish = ZT.ZenohTransport.publish_safe


def _stamped_outlet_publish(self, agent, body, encoding):
    _current["put0"] = clock()
    try:
        return _outlet_publish(self, agent, body, encoding)
    finally:
        _current["put1"] = clock()



def _stamped_publish(self, agent, reply, enc, strict_json=False):
    _current["pub0"] = clock()
    try:
        return _publish(self, agent, reply, enc, strict_json)
    finally:
        _current["pub1"] = clock()
        if "rx" in _current and "filter0" in _current:  # a desired's (not the watchdog's) safe message
            records[int(reply["seq"])] = dict(_current, latency_us=float(reply.get("latency_us", 0.0)))
            _current.clear()


class _Marker:
    """What ``_ordered`` returns under RTA_PROFILE_HOT_STREAMS: the handler, for the session proxy."""

    def __init__(self, handle):
        self.handle = handle


class _Dummy:
    def undeclare(self):
        pass


class _SessionProxy:
    """A Zenoh session seen through an experiment: everything not overridden is the session's own."""

    def __init__(self, session):
        self._s = session

    def __getattr__(self, name):
        return getattr(self._s, name)

    def __enter__(self):
        self._s.__enter__()
        return self

    def __exit__(self, *exc):
        return self._s.__exit__(*exc)


class _ExpressSafe(_SessionProxy):
    """A session proxy (experiment only): every ``.../safe`` publisher is declared ``express``."""

    def declare_publisher(self, key, **kw):
        if str(key).endswith("/safe"):
            kw["express"] = True
        return self._s.declare_publisher(key, **kw)


class _HotSession(_SessionProxy):
    """A session proxy (experiment only): the state and desired subscribers become one FIFO-channel
    subscriber on ``rta/<svc>/*/*`` (remote origin) drained by a thread that busy-polls ``spin_s``."""

    def __init__(self, session, spin_s):
        super().__init__(session)
        self._spin_s, self._handlers, self._sub = spin_s, {}, None

    def declare_subscriber(self, key, handler=None, **kw):
        if not isinstance(handler, _Marker):
            return self._s.declare_subscriber(key, handler, **kw)
        key = str(key)
        self._handlers[key.rsplit("/", 1)[1]] = handler.handle
        if self._sub is not None:
            return _Dummy()
        import threading

        self._sub = self._s.declare_subscriber(key.rsplit("/", 2)[0] + "/*/*", ZT.zenoh.handlers.FifoChannel(1024),
                                               allowed_origin=ZT.zenoh.Locality.REMOTE)
        threading.Thread(target=self._hot, daemon=True, name="rta-streams-hot").start()
        return self._sub

    def _hot(self):
        ch = self._sub.handler
        try_recv, spin_s = ch.try_recv, self._spin_s
        while True:
            sample = try_recv()
            if sample is None and _warm_spin["prewarm"] is not None:
                sample = self._warm_then_spin(try_recv)
            if sample is None:
                end = clock() + spin_s
                while sample is None and clock() < end:
                    sample = try_recv()
                if sample is None:
                    try:
                        sample = ch.recv()
                    except Exception:  # noqa: BLE001
                        return
            t_rx = clock()
            handle = self._handlers.get(str(sample.key_expr).rsplit("/", 1)[1])
            if handle is not None:
                _timed(handle, t_rx)(sample)
            del sample

    def _warm_then_spin(self, try_recv):
        return _warm_then_spin_impl(try_recv)


def _install_prewarm(lead: float) -> "PreWarm":
    """A :class:`PreWarm` on the host (experiments): each accepted desired schedules a warm-up of its
    agent's filter (``RTAFilter.warmup`` on the assembled state and that desired, under the agent's
    lock: the filter state is restored), ``lead`` s before the next one is expected."""
    handle_desired, start = H.ServiceHost.handle_desired, H.ServiceHost.start
    last: dict = {}

    def warm(host, agent):
        x, u_dt = host.assembler.full_state(), last.get(agent)
        if x is not None and u_dt is not None:
            with host.agents[agent].lock:
                host.agents[agent].rta.warmup(x, *u_dt)

    def patched_start(self):
        _warm_spin["prewarm"] = self.prewarm = PreWarm(lambda agent: warm(self, agent), lead)
        records[-1] = self.prewarm.__dict__  # warmed / skipped / failed, in the stamps file
        start(self)

    def patched(self, agent, payload, encoding):
        arrived = time.monotonic()
        reply = handle_desired(self, agent, payload, encoding)
        if reply is not None:
            obj = json.loads(payload)
            last[agent] = (np.asarray(obj["u_des"], np.float64), float(obj["dt"]))
            self.prewarm.note(agent, arrived, float(obj["dt"]))
        return reply

    H.ServiceHost.handle_desired, H.ServiceHost.start = patched, patched_start


def _run_in_order_warming(stream) -> None:
    """The stream worker (``--prewarm-us``): blocks for the next sample at most until a warm-up is due."""
    while True:
        prewarm = _warm_spin["prewarm"]
        timeout = None if prewarm is None else prewarm.wait_time()
        try:
            item = stream.get(timeout=timeout)
        except queue.Empty:
            prewarm.run_due()
            continue
        if item is None:
            return
        handle, sample = item
        handle(sample)


class PreWarm:
    """When to run each streamed agent's filter off the record: ``lead`` seconds before its next
    desired command is due. The thread that decides the stream asks :meth:`wait_time` how long it
    may block for the next sample and calls :meth:`run_due` when that time has passed.

    Why: at a period of tens of ms every decision is a cold call. The filter's code and data have
    left the CPU's caches by the time the next desired arrives (the multirotor filter, in one
    process on the 2-core development VM: 21 µs back-to-back, about 320 µs after a 20 ms pause,
    the same after 20 ms of busy-polling, 64 µs when the same filter ran once 2 ms before on the
    same thread; warmed on another thread, the decision was hardly faster: the caches that matter
    are the core's). A thread that stays awake does not help; running the filter's own code
    shortly before, on the deciding thread, does.

    The next desired is expected one ``dt`` (the period the sender states in each desired) after
    the last one arrived. Only a slow stream is warmed: ``dt`` more than ``4 * lead`` (a faster
    stream is warm from its own calls) and at most ``max_dt``. One warm-up per desired (a stream
    that stopped is not warmed), skipped when it comes due more than ``lead`` late (past the
    expected arrival). ``warm(agent)`` must not change what any decision sees
    (``RTAFilter.warmup`` under the agent's lock: it restores the filter state); its exceptions
    are caught and counted here (a warm-up is an optimisation, never a decision)."""

    def __init__(self, warm: Callable[[str], None], lead: float, max_dt: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        if not (0.0 < lead < max_dt):
            raise ValueError(f"lead must be > 0 and below max_dt ({max_dt} s), got {lead!r}")
        self.warm = warm
        self.lead = float(lead)
        self.max_dt = float(max_dt)
        self.clock = clock
        self.warmed = 0  # warm-ups run (the tests and the benchmark read it)
        self.skipped = 0  # warm-ups that came due too late to help
        self.failed = 0  # warm-ups that raised
        self._due: dict[str, float] = {}  # agent -> when to warm it (monotonic)
        self._lock = threading.Lock()

    def note(self, agent: str, arrived: float, dt: float) -> None:
        """A desired of ``agent`` that arrived at ``arrived`` (monotonic) stating period ``dt``."""
        with self._lock:
            if 4.0 * self.lead < dt <= self.max_dt:  # False for a NaN dt too
                self._due[agent] = arrived + dt - self.lead
            else:
                self._due.pop(agent, None)

    def forget(self, agent: str | None = None) -> None:
        """No warm-up pending for ``agent`` (None: any): a reset, its stream starts again."""
        with self._lock:
            if agent is None:
                self._due.clear()
            else:
                self._due.pop(agent, None)

    def wait_time(self, now: float | None = None) -> float | None:
        """Seconds until the earliest warm-up is due (0 if one is), None if none is pending."""
        with self._lock:
            if not self._due:
                return None
            earliest = min(self._due.values())
        now = self.clock() if now is None else now
        return max(0.0, earliest - now)

    def run_due(self, now: float | None = None) -> int:
        """Run every warm-up that is due (in due order); the number run."""
        now = self.clock() if now is None else now
        with self._lock:
            due = sorted((t, a) for a, t in self._due.items() if t <= now)
            for _, agent in due:
                del self._due[agent]
        ran = 0
        for t, agent in due:
            if now - t > self.lead:  # past the desired's expected arrival: it would only delay it
                self.skipped += 1
                continue
            try:
                self.warm(agent)
                self.warmed += 1
                ran += 1
            except Exception:  # noqa: BLE001 - a failed warm-up costs only its latency, never a decision
                self.failed += 1
        return ran


_warm_spin: dict = {"prewarm": None}


def _warm_then_spin_impl(try_recv):
    """Experiment: while a warm-up is pending, nap in 1 ms steps (polling between); once due, warm
    the filter and busy-poll up to 2 leads for the desired, so it finds this core's caches warm."""
    prewarm = _warm_spin["prewarm"]
    while True:
        w = prewarm.wait_time()
        if w is None:
            return None
        if w > 0:
            time.sleep(min(w, 0.001))
            sample = try_recv()
            if sample is not None:
                return sample
            continue
        prewarm.run_due()
        end = clock() + 2 * prewarm.lead
        while clock() < end:
            sample = try_recv()
            if sample is not None:
                return sample
        return None


def main() -> int:
    out, argv = sys.argv[1], sys.argv[2:]
    ZT._ordered = _stamped_ordered
    warm_spin_us = os.environ.get("RTA_PROFILE_WARM_SPIN_US")
    if warm_spin_us:  # experiment: the hot stream thread warms the filter, then busy-polls for the desired
        _install_prewarm(int(warm_spin_us) * 1e-6)
        os.environ.setdefault("RTA_PROFILE_HOT_STREAMS", "1")
    lead_us = os.environ.get("RTA_PROFILE_PREWARM_US")
    if lead_us:  # experiment: the stream worker warms the filter before each expected desired (no spin)
        _install_prewarm(int(lead_us) * 1e-6)
        ZT._run_in_order = _run_in_order_warming
    if os.environ.get("RTA_PROFILE_SAFE_EXPRESS"):  # experiment: the safe publishers express
        open_session = ZT.zenoh.open
        ZT.zenoh.open = lambda conf: _ExpressSafe(open_session(conf))
    hot = os.environ.get("RTA_PROFILE_HOT_STREAMS")
    if hot:  # experiment: the stream path on a hot thread (bench/bridge_profile.py --hot-streams-us)
        spin_s = int(hot) * 1e-6
        real_open = ZT.zenoh.open
        ZT._ordered = lambda stream, handle: _Marker(handle)
        ZT.zenoh.open = lambda conf: _HotSession(real_open(conf), spin_s)
    H.ServiceHost.decide = _stamped_decide
    H.ServiceHost._publish_safe = _stamped_publish
    ZT.ZenohTransport.publish_safe = _stamped_outlet_publish

    def dump():
        with open(out, "w") as fh:
            json.dump(records, fh, default=str)

    atexit.register(dump)
    from rta_service.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())

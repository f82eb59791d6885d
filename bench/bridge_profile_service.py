"""``rta-service`` with the stream path stamped: the service side of ``bench/bridge_profile.py``.

    python bench/bridge_profile_service.py OUT.json serve --config svc.toml --listen tcp/127.0.0.1:PORT

Wraps (in this process only, nothing in the package changes) the transport's stream callback, the
host's ``handle_desired``, the filter call (``ServiceHost.decide``) and the ``safe`` put, and stamps
each desired with ``time.perf_counter()`` (CLOCK_MONOTONIC: the same clock in every process on the
host, so the bridge's stamps and these line up): Zenoh's receiving thread has it (``rx``), the
stream worker takes it (``worker``), the filter starts and ends (``filter0``/``filter1``), the
``safe`` put starts and returns (``pub0``/``pub1``). Written to OUT.json at exit (SIGTERM included).
"""

from __future__ import annotations

import atexit
import json
import os
import sys
import time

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


class _HotSession:
    """A session proxy (experiment only): the state and desired subscribers become one FIFO-channel
    subscriber on ``rta/<svc>/*/*`` (remote origin) drained by a thread that busy-polls ``spin_s``."""

    def __init__(self, session, spin_s):
        self._s, self._spin_s, self._handlers, self._sub = session, spin_s, {}, None

    def __getattr__(self, name):
        return getattr(self._s, name)

    def __enter__(self):
        self._s.__enter__()
        return self

    def __exit__(self, *exc):
        return self._s.__exit__(*exc)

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


def main() -> int:
    out, argv = sys.argv[1], sys.argv[2:]
    ZT._ordered = _stamped_ordered
    hot = os.environ.get("RTA_PROFILE_HOT_STREAMS")
    if hot:  # experiment: the stream path on a hot thread (bench/bridge_profile.py --hot-streams-us)
        spin_s = int(hot) * 1e-6
        real_open = ZT.zenoh.open
        ZT._ordered = lambda stream, handle: _Marker(handle)
        ZT.zenoh.open = lambda conf: _HotSession(real_open(conf), spin_s)
    H.ServiceHost.decide = _stamped_decide
    H.ServiceHost._publish_safe = _stamped_publish

    def dump():
        with open(out, "w") as fh:
            json.dump(records, fh)

    atexit.register(dump)
    from rta_service.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())

"""Each setpoint decided by the RTA service over Zenoh, on the protocol's streams (docs/protocol.md).

One bridge per vehicle, one agent each (``uav1`` …), several bridges sharing one
service: each bridge publishes **its own vehicle's part** of the state on
``rta/<svc>/<agent>/state`` (every ``LOCAL_POSITION_NED``), and each desired
acceleration on ``rta/<svc>/<agent>/desired``; the service assembles the full
state from every agent's latest part (so agent ``uav1``'s filter sees
``uav2``'s and ``uav3``'s positions and keeps its separation from them) and
publishes the decision on ``rta/<svc>/<agent>/safe``, which this waits for by
sequence number. A decision that does not come within the deadline is
``None``: the caller holds.

At start-up it waits for the service's liveliness token, checks the status'
layout (the agent is served, its part is the 6 entries ``[n, e, d, vn, ve, vd]``,
3 controls, and no shared entries this bridge cannot supply) and resets the
agent (a new bridge starts its seq and t at 0).
"""

from __future__ import annotations

import collections
import math
import queue
import time

import numpy as np

from rta_service.service.client import FilterReply, RTAClient

STATE_PART = 6  # [n, e, d, vn, ve, vd]
CONTROL_DIM = 3  # [an, ae, ad]


class ServiceMismatch(ValueError):
    """The service does not serve what this bridge needs (names what and how to fix it)."""


class NoDecision(Exception):
    """No usable decision: ``reason`` is ``service_silent`` (none within the deadline) or ``bad_reply``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class ServiceDecider:
    """Streams one vehicle's state and desired accelerations to the service and waits for each decision.

    ``spin_s`` > 0: after each desired command the bridge thread busy-waits (letting go of the GIL each
    turn) up to that long for the reply before it blocks, so a thread that never slept takes it; it costs
    that much CPU per decision at most (0, the default: it blocks at once)."""

    def __init__(self, agent: str, connect: list[str], service: str = "rta", mode: str = "peer",
                 lease_ms: int = 1000, ready_timeout: float = 30.0, zenoh_config: str | None = None,
                 spin_s: float = 0.0):
        self.agent = agent
        if not (math.isfinite(spin_s) and 0.0 <= spin_s <= 0.1):
            raise ValueError(f"spin_s must be 0 to 0.1 s, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self.client = RTAClient(connect=list(connect), service=service, mode=mode, timeout=5.0, lease_ms=lease_ms,
                                zenoh_config_file=zenoh_config)
        try:
            self.client.wait_ready(ready_timeout)
            status = self.client.status(timeout=5.0)
            self.lower, self.upper = self._check(status)
            self.status = status
            self.client.reset(agent, timeout=5.0)
        except Exception:
            self.client.close()
            raise
        self._t0 = time.monotonic()
        import zenoh

        from rta_service.service import protocol as P

        self._P = P
        self._lo, self._hi = tuple(self.lower.tolist()), tuple(self.upper.tolist())  # the checks on plain floats
        # express: each message leaves at once instead of waiting for a batch (a setpoint is latency-bound;
        # 50 Hz per vehicle is far from any throughput limit). REAL_TIME priority for the same reason.
        opts = {"encoding": zenoh.Encoding(P.JSON), "express": True, "priority": zenoh.Priority.REAL_TIME}
        self._state_pub = self.client.session.declare_publisher(self.client.keys.state(agent), **opts)
        self._desired_pub = self.client.session.declare_publisher(self.client.keys.desired(agent), **opts)
        self._replies: queue.SimpleQueue = queue.SimpleQueue()  # the awaited seq's reply, handed to decide()
        self._waiting: int | None = None
        self.last_reply_at = -math.inf
        # desired put -> its reply in hand (both Zenoh hops and the service); the latency benchmark reads it
        self.round_trip_us: collections.deque = collections.deque(maxlen=100_000)
        # indirect=False: the reply is parsed on Zenoh's receiving thread and handed straight to the waiting
        # bridge thread. The default (indirect) callback runs on one more Python thread of zenoh-python's,
        # a second thread wake-up on every decision's critical path.
        self._safe_sub = self.client.session.declare_subscriber(
            self.client.keys.safe(agent), zenoh.handlers.Callback(self._on_sample, indirect=False))

    def _check(self, status: dict) -> tuple[np.ndarray, np.ndarray]:
        agent = self.agent
        layout = status.get("layout") or {}
        served = status.get("agents") or []
        if agent not in served:
            raise ServiceMismatch(f"service {status.get('service')!r} (scenario {status.get('scenario')!r}) does not serve "
                                  f"agent {agent!r} (it serves {', '.join(served)}): start it with the multirotor scenario "
                                  f"and enough vehicles, or give --agent one of those")
        parts = layout.get("parts") or {}
        if len(parts.get(agent, ())) != STATE_PART or int(status.get("control_dim", -1)) != CONTROL_DIM:
            raise ServiceMismatch(f"agent {agent!r}'s state part is {len(parts.get(agent, ()))} entries and the control "
                                  f"{status.get('control_dim')}: the bridge sends [n, e, d, vn, ve, vd] and takes [an, ae, ad] "
                                  "(the multirotor scenario)")
        if parts.get("shared"):
            raise ServiceMismatch(f"scenario {status.get('scenario')!r} has shared state entries, which no vehicle sends")
        info = (layout.get("agents") or {}).get(agent) or {}
        lo, hi = info.get("control_lower"), info.get("control_upper")
        if lo is None or hi is None or None in lo or None in hi:
            raise ServiceMismatch(f"agent {agent!r}'s filter states no finite control bounds: the bridge needs them "
                                  "to check every decision")
        return np.asarray(lo, np.float64), np.asarray(hi, np.float64)

    @property
    def alive(self) -> bool:
        return self.client.alive

    def now(self) -> float:
        return time.monotonic() - self._t0

    def publish_state(self, x: np.ndarray) -> None:
        self._state_pub.put(self._dumps({"v": self._P.PROTOCOL_VERSION, "t": self.now(), "x": x.tolist()}))

    def _dumps(self, msg: dict) -> bytes:
        """``msg`` as JSON: orjson when every number is finite (the common case, ~25x faster), else the
        protocol's own writer, whose ``NaN``/``Infinity`` literals the service refuses by name."""
        numbers = [msg["t"], msg.get("dt", 0.0), *msg.get("x", ()), *msg.get("u_des", ())]
        finite = all(map(math.isfinite, numbers))
        return self._P.dumps(msg, self._P.JSON, finite=finite)

    def _on_sample(self, sample) -> None:
        """Zenoh's receiving thread: a ``safe`` message, checked by the protocol's reply parser."""
        try:
            P = self._P
            obj = P.loads(sample.payload.to_bytes(), P.normalize_encoding(sample.encoding))
            att = sample.attachment
            reply = FilterReply.from_message(obj, None if att is None else att.to_bytes())
        except Exception:  # noqa: BLE001 - never raise into zenoh; an unparsable reply is none (the caller holds)
            return
        self._on_safe(reply)

    def _on_safe(self, reply: FilterReply) -> None:
        if reply.seq == self._waiting:
            self._replies.put(reply)
        self.last_reply_at = time.monotonic()

    def decide(self, u_des: np.ndarray, dt: float, wait: float) -> FilterReply:
        """The service's decision on ``u_des``; :class:`NoDecision` if none came within ``wait`` s
        (``service_silent``) or it is not usable (``bad_reply``: a wrong length, a non-finite entry, or
        outside the control bounds)."""
        replies = self._replies
        while not replies.empty():  # a reply that came just after an earlier decide() gave up
            replies.get_nowait()
        seq = self.client.next_seq(self.agent)
        self._waiting = seq
        msg = {"v": self._P.PROTOCOL_VERSION, "seq": seq, "t": self.now(), "u_des": [float(e) for e in u_des],
               "dt": float(dt)}
        t_put = time.perf_counter()
        self._desired_pub.put(self._dumps(msg))
        end = time.monotonic() + wait
        if self.spin_s > 0.0:  # a thread that never slept takes the reply (the wake-up costs more when loaded)
            spin_end = min(end, time.monotonic() + self.spin_s)
            while replies.empty() and time.monotonic() < spin_end:
                time.sleep(0)  # lets go of the GIL: Zenoh's receiving thread needs it to hand the reply over
        try:
            while True:
                left = end - time.monotonic()
                try:
                    reply = replies.get(timeout=left) if left > 0 else replies.get_nowait()
                except queue.Empty:
                    raise NoDecision("service_silent", f"no decision for {self.agent} seq {seq} within "
                                                       f"{wait * 1e3:.0f} ms") from None
                if reply.seq == seq:
                    break
        finally:
            self._waiting = None
        self.round_trip_us.append((time.perf_counter() - t_put) * 1e6)
        u = reply.u
        vals = u.tolist() if u.shape == (CONTROL_DIM,) else None
        tol = 1e-9
        if vals is None or not all(math.isfinite(e) and lo - tol <= e <= hi + tol
                                   for e, lo, hi in zip(vals, self._lo, self._hi)):
            raise NoDecision("bad_reply", f"decision {u.tolist()} is not 3 finite numbers within "
                                          f"{self.lower.tolist()}..{self.upper.tolist()}")
        return reply

    def close(self) -> None:
        for pub in (self._state_pub, self._desired_pub, self._safe_sub):
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be gone already
                pass
        self.client.close()

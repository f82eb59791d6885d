"""The imperative shell: Zenoh session, queryables, streams, status, liveliness.

Threading: Zenoh runs callbacks on its own threads. Each agent's filter
object (and its seq/t bookkeeping) is guarded by that agent's lock; no
exception ever leaves a callback (it becomes an error reply or an error
message, and is counted). The desired command is never passed through
unchecked: if the filter raises unexpectedly the reply carries the agent's
backup action (or, when that cannot be computed, the fail-safe command) with
``fallback = "internal_error"``.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rta_service.service import protocol as P
from rta_service.service.config import ServiceConfig, check_against_scenario, zenoh_config
from rta_service.service.scenario import Scenario, shared_slice, slice_len
from rta_service.service.streams import StateAssembler, Watchdog

log = logging.getLogger("rta_service.service")

try:
    from rta_service import InvalidInputError  # type: ignore[attr-defined]
except ImportError:  # core not importable: only the demo's own class can be raised
    InvalidInputError = None  # type: ignore[assignment]

LATENCY_WINDOW = 8192


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("rta-service")
    except Exception:  # noqa: BLE001
        return "unknown"


@dataclass
class AgentRuntime:
    name: str
    rta: Any
    deadline: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    last_seq: int | None = None
    last_t: float | None = None
    last_payload: bytes | None = None
    last_reply: dict | None = None
    requests: int = 0
    interventions: int = 0
    fallbacks: int = 0
    errors: int = 0
    watchdog: int = 0
    stale_state: int = 0
    safe_published: int = 0
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=LATENCY_WINDOW))
    error_codes: collections.Counter = field(default_factory=collections.Counter)

    def reset(self):
        self.rta.reset()
        self.last_seq = self.last_t = self.last_payload = self.last_reply = None

    def counters(self) -> dict:
        lat = np.asarray(self.latencies, dtype=np.float64)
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


class RTAServer:
    """Serves one filter per agent of a scenario over Zenoh."""

    def __init__(self, scenario: Scenario, cfg: ServiceConfig):
        self.scenario = scenario
        self.cfg = cfg
        self.prefix = f"rta/{cfg.name}"
        self.agent_names = check_against_scenario(cfg, scenario)
        self.state_dim = int(scenario.state_dim)
        self.control_dim = int(scenario.control_dim)
        self.shared = shared_slice(scenario)
        self.agents: dict[str, AgentRuntime] = {}
        for a in self.agent_names:
            rta = scenario.make_filter(a, kind=cfg.filter_kind, **cfg.filter_options)
            self.agents[a] = AgentRuntime(a, rta, cfg.deadline_for(a))
        self.assembler = StateAssembler(self.state_dim, dict(scenario.agent_slices), self.shared, self.agent_names)
        # every part a decision uses (each agent's slice, the shared entries) has its own deadline
        self.part_deadlines = {part: cfg.part_deadline(part) for part in self.assembler.parts()}
        self.watchdog = Watchdog(self.assembler, {a: r.deadline for a, r in self.agents.items()},
                                 cfg.watchdog_period, self._on_stale)
        self.service_errors = collections.Counter()  # errors not attributable to a served agent
        self._last_desired_seq: dict[str, int] = {}
        self._session = None
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._token = None
        self._started = None
        self._closed = threading.Event()

    # ------------------------------------------------------------------ filter core
    def _fail_safe_u(self, agent: str, x: np.ndarray | None) -> np.ndarray:
        """The fail-safe command, always within the agent filter's control bounds."""
        u = np.zeros(self.control_dim)
        if self.cfg.fail_safe != "zero" and x is not None:
            try:
                cand = np.asarray(self.scenario.fail_safe(agent, x), dtype=np.float64).reshape(self.control_dim)
                if np.all(np.isfinite(cand)):
                    u = cand
            except Exception:  # noqa: BLE001
                log.exception("fail_safe(%s) raised; using zero command", agent)
        system = getattr(getattr(self.agents.get(agent), "rta", None), "system", None)
        if system is not None:
            u = np.clip(u, system.control_lower, system.control_upper)
        return u

    def _internal_error_u(self, rt: AgentRuntime, x) -> np.ndarray:
        """The command for an internal error: the agent filter's backup action at ``x`` when it
        can be computed (finite, from the backup controller), else :meth:`_fail_safe_u`; always
        within the bounds. The filter state is left as it was (the decision failed)."""
        fallback = getattr(rt.rta, "fallback_action", None)
        system = getattr(rt.rta, "system", None)
        if fallback is not None and system is not None and x is not None and self.cfg.fail_safe != "zero":
            try:
                from rta_service.filters.base import MODE_BACKUP

                xa = np.asarray(x, dtype=np.float64).reshape(self.state_dim)
                if np.all(np.isfinite(xa)):
                    u, _, mode = fallback(rt.rta.state, xa)
                    u = np.asarray(u, dtype=np.float64).reshape(self.control_dim)
                    if int(mode) == MODE_BACKUP and np.all(np.isfinite(u)):
                        return np.clip(u, system.control_lower, system.control_upper)
            except Exception:  # noqa: BLE001
                log.exception("backup action for %s failed; using the fail-safe", rt.name)
        return self._fail_safe_u(rt.name, x)

    def _run_filter(self, rt: AgentRuntime, seq: int, t: float, x, u_des, dt, payload: bytes | None, t0: float) -> dict:
        """Checks seq/t, runs the filter, updates counters. Caller holds rt.lock.
        Raises ProtocolError for rejected requests."""
        if rt.last_seq is not None:
            if seq == rt.last_seq and payload is not None and payload == rt.last_payload and rt.last_reply is not None:
                return rt.last_reply  # an identical retry: replay, do not filter twice
            if seq <= rt.last_seq:
                raise P.ProtocolError(P.E_SEQ, f"seq {seq} is not after the last accepted seq {rt.last_seq}")
        if rt.last_t is not None and t < rt.last_t:
            raise P.ProtocolError(P.E_TIME, f"t {t} is older than the last accepted t {rt.last_t}")
        try:
            result = rt.rta.filter(x, u_des, dt)
            reply = P.result_to_reply(seq, result, 0.0)
            u = reply["u"]
            if len(u) != self.control_dim or not all(map(math.isfinite, u)):
                raise RuntimeError(f"filter returned a bad command {reply['u']!r}")
        except Exception as exc:  # noqa: BLE001
            if InvalidInputError is not None and isinstance(exc, InvalidInputError):
                raise P.ProtocolError(P.E_INVALID_INPUT, str(exc)) from None
            if type(exc).__name__ == "InvalidInputError":
                raise P.ProtocolError(P.E_INVALID_INPUT, str(exc)) from None
            log.exception("filter for %s raised; replying with the fail-safe", rt.name)
            rt.errors += 1
            rt.error_codes[P.E_INTERNAL] += 1
            reply = P.fail_safe_reply(seq, self._internal_error_u(rt, x), P.FALLBACK_INTERNAL)
        rt.last_seq, rt.last_t, rt.last_payload = seq, t, payload
        rt.requests += 1
        if reply["intervening"]:
            rt.interventions += 1
        if reply["fallback"] is not None:
            rt.fallbacks += 1
        lat = (time.perf_counter() - t0) * 1e6
        reply["latency_us"] = lat
        rt.latencies.append(lat)
        rt.last_reply = reply
        return reply

    def handle_filter(self, agent: str, payload: bytes, encoding: Any) -> tuple[bool, bytes, str]:
        """Serve one filter request: (ok, reply bytes, encoding). Never raises."""
        t0 = time.perf_counter()
        enc = P.JSON
        rt = None
        try:
            enc = P.normalize_encoding(encoding)
            rt = self.agents.get(agent)
            if rt is None:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {agent!r} is not served here (agents: {', '.join(self.agent_names)})")
            req = P.decode_filter_request(payload, enc, self.state_dim, self.control_dim)
            with rt.lock:
                reply = self._run_filter(rt, req.seq, req.t, req.x, req.u_des, req.dt, payload, t0)
            return True, P.encode_reply(reply, enc), enc
        except P.ProtocolError as exc:
            self._count_error(rt, exc.code)
            return False, P.error_payload(exc.code, exc.message, enc), enc
        except Exception as exc:  # noqa: BLE001 - never escape
            log.exception("unexpected failure serving %s", agent)
            self._count_error(rt, P.E_INTERNAL)
            return False, P.error_payload(P.E_INTERNAL, f"{type(exc).__name__}: {exc}", enc), enc

    def _count_error(self, rt: AgentRuntime | None, code: str):
        if rt is None:
            self.service_errors[code] += 1
        else:
            rt.errors += 1
            rt.error_codes[code] += 1

    # ------------------------------------------------------------------ streams
    def handle_state(self, agent: str, payload: bytes, encoding: Any) -> str | None:
        """Store a state part; returns an error code or None. Never raises."""
        rt = self.agents.get(agent)
        try:
            enc = P.normalize_encoding(encoding)
            if agent not in self.scenario.agent_slices:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"no agent {agent!r} in scenario {self.scenario.name!r}")
            own = slice_len(self.scenario.agent_slices[agent], self.state_dim)
            upd = P.parse_state_update(P.loads(payload, enc), own, self.state_dim, self.assembler.shared_dim)
            last = self.assembler.last_t(agent)
            if last is not None and upd.t < last:
                raise P.ProtocolError(P.E_TIME, f"state t {upd.t} is older than the last one {last}")
            self.assembler.update(agent, upd.t, upd.x, upd.shared)
            if rt is not None:
                self.watchdog.arm(agent)
            return None
        except P.ProtocolError as exc:
            self._count_error(rt, exc.code)
            self._publish_error(agent, exc.code, exc.message)
            return exc.code
        except Exception:  # noqa: BLE001 - logged with its traceback, counted, never fatal
            log.exception("unexpected failure handling state of %s", agent)
            self._count_error(rt, P.E_INTERNAL)
            return P.E_INTERNAL

    def handle_desired(self, agent: str, payload: bytes, encoding: Any) -> dict | None:
        """Filter a streamed desired command against the assembled state and
        publish the safe command (or the flagged fail-safe). Never raises."""
        t0 = time.perf_counter()
        rt = self.agents.get(agent)
        enc = P.JSON
        try:
            enc = P.normalize_encoding(encoding)
            if rt is None:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {agent!r} is not served here")
            cmd = P.parse_desired(P.loads(payload, enc), self.control_dim)
            self.watchdog.arm(agent)
            self._last_desired_seq[agent] = cmd.seq
            x = self.assembler.full_state()
            now = time.monotonic()
            with rt.lock:
                stale = [] if x is None else self.assembler.stale_parts(self.part_deadlines, now)
                if x is None or not self.assembler.is_fresh(agent, rt.deadline, now) or stale:
                    # own part stale: the watchdog's case; another part stale: stale_state
                    if x is None:
                        reason = P.FALLBACK_NO_STATE
                    elif not self.assembler.is_fresh(agent, rt.deadline, now):
                        reason = P.FALLBACK_WATCHDOG
                    else:
                        reason = P.FALLBACK_STALE
                        rt.stale_state += 1
                    reply = P.fail_safe_reply(cmd.seq, self._fail_safe_u(agent, x if x is not None else self.assembler.latest()), reason,
                                              (time.perf_counter() - t0) * 1e6, stale=None if x is None else stale)
                    rt.requests += 1
                    rt.fallbacks += 1
                    rt.interventions += 1
                else:
                    reply = self._run_filter(rt, cmd.seq, cmd.t, x, cmd.u_des, cmd.dt, None, t0)
            self._publish_safe(agent, reply, enc)
            return reply
        except P.ProtocolError as exc:
            self._count_error(rt, exc.code)
            self._publish_error(agent, exc.code, exc.message)
            return None
        except Exception:  # noqa: BLE001 - logged with its traceback, counted, never fatal
            log.exception("unexpected failure handling desired of %s", agent)
            self._count_error(rt, P.E_INTERNAL)
            return None

    def _on_stale(self, agent: str, age: float):
        rt = self.agents[agent]
        x = self.assembler.latest()
        reply = P.fail_safe_reply(self._last_desired_seq.get(agent, -1), self._fail_safe_u(agent, x), P.FALLBACK_WATCHDOG,
                                  stale=self.assembler.stale_parts(self.part_deadlines))
        with rt.lock:
            rt.watchdog += 1
            rt.fallbacks += 1
        self._publish_safe(agent, reply, P.JSON)

    def _publish_safe(self, agent: str, reply: dict, enc: str):
        pub = self._publishers.get(agent)
        if pub is None:
            return
        try:
            import zenoh

            pub.put(P.encode_reply(reply, enc), encoding=zenoh.Encoding(enc))
            self.agents[agent].safe_published += 1
        except Exception:  # noqa: BLE001
            log.exception("publishing safe command for %s failed", agent)

    def _publish_error(self, agent: str, code: str, message: str):
        if self._session is None:
            return
        try:
            import zenoh

            self._session.put(f"{self.prefix}/{agent}/error", P.error_payload(code, message),
                              encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001
            pass

    # ------------------------------------------------------------------ status / reset
    def status(self) -> dict:
        return {
            "v": P.PROTOCOL_VERSION,
            "protocol_version": P.PROTOCOL_VERSION,
            "version": _package_version(),
            "service": self.cfg.name,
            "scenario": str(getattr(self.scenario, "name", "?")),
            "filter_kind": self.cfg.filter_kind,
            "agents": list(self.agent_names),
            "state_dim": self.state_dim,
            "control_dim": self.control_dim,
            "encodings": list(P.ENCODINGS),
            "deadlines": {a: r.deadline for a, r in self.agents.items()},
            "part_deadlines": dict(self.part_deadlines),
            "instance": {"pid": os.getpid(), "zid": None if self._session is None else str(self._session.zid())},
            "uptime_s": 0.0 if self._started is None else time.monotonic() - self._started,
            "counters": {a: r.counters() for a, r in self.agents.items()},
            "service_errors": dict(self.service_errors),
            "streaming": {"armed": sorted(self.watchdog.armed()), "missing": self.assembler.missing()},
        }

    def reset(self, agents: list[str] | None = None) -> list[str]:
        names = self.agent_names if not agents else agents
        for a in names:
            if a not in self.agents:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {a!r} is not served here")
        for a in names:
            rt = self.agents[a]
            with rt.lock:
                rt.reset()
            self.watchdog.disarm(a)
        return list(names)

    # ------------------------------------------------------------------ lifecycle
    def warmup(self):
        """Compile every filter and exercise the whole request path once, then reset."""
        x0 = np.asarray(self.scenario.initial_state(), dtype=np.float64)
        dt = float(getattr(self.scenario, "dt", 0.1) or 0.1)
        for a, rt in self.agents.items():
            primary = getattr(self.scenario, "primary", None)
            try:
                u0 = np.asarray(primary(a, x0, 0.0), dtype=np.float64) if primary else np.zeros(self.control_dim)
            except Exception:  # noqa: BLE001
                u0 = np.zeros(self.control_dim)
            if hasattr(rt.rta, "warmup"):
                rt.rta.warmup(x0, u0, dt)
            for enc in P.ENCODINGS:
                for i in range(3):
                    body = P.dumps(P.filter_request(i, 0.0, x0, u0, dt), enc)
                    self.handle_filter(a, body, enc)
                    with rt.lock:
                        rt.reset()
            rt.requests = rt.interventions = rt.fallbacks = rt.errors = 0
            rt.latencies.clear()
            rt.error_codes.clear()
        P.dumps(self.status())

    def start(self):
        import zenoh

        if self.cfg.warmup:
            self.warmup()
        self._session = zenoh.open(zenoh_config(self.cfg.zenoh))
        s = self._session
        pre = self.prefix

        encodings = {e: zenoh.Encoding(e) for e in P.ENCODINGS}  # built once, not per reply

        def on_filter(query):
            try:
                key = query.key_expr
                agent = str(key).split("/")[2]
                payload = query.payload.to_bytes() if query.payload is not None else b""
                ok, body, enc = self.handle_filter(agent, payload, query.encoding)
                if ok:
                    query.reply(key, body, encoding=encodings[enc])
                else:
                    query.reply_err(body, encoding=encodings[enc])
            except Exception:  # noqa: BLE001
                log.exception("filter callback failed")

        def on_status(query):
            try:
                query.reply(query.key_expr, P.dumps(self.status()), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception as exc:  # noqa: BLE001
                try:
                    query.reply_err(P.error_payload(P.E_INTERNAL, str(exc)), encoding=zenoh.Encoding.APPLICATION_JSON)
                except Exception:  # noqa: BLE001
                    pass

        def on_reset(query):
            try:
                parts = str(query.key_expr).split("/")
                agents = [parts[2]] if len(parts) == 4 else None
                done = self.reset(agents)
                query.reply(query.key_expr, P.dumps({"v": P.PROTOCOL_VERSION, "reset": done}),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
            except P.ProtocolError as exc:
                self.service_errors[exc.code] += 1
                query.reply_err(P.error_payload(exc.code, exc.message), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception as exc:  # noqa: BLE001
                try:
                    query.reply_err(P.error_payload(P.E_INTERNAL, str(exc)), encoding=zenoh.Encoding.APPLICATION_JSON)
                except Exception:  # noqa: BLE001
                    pass

        def on_state(sample):
            try:
                self.handle_state(str(sample.key_expr).split("/")[2], sample.payload.to_bytes(), sample.encoding)
            except Exception:  # noqa: BLE001
                log.exception("state callback failed")

        def on_desired(sample):
            try:
                self.handle_desired(str(sample.key_expr).split("/")[2], sample.payload.to_bytes(), sample.encoding)
            except Exception:  # noqa: BLE001
                log.exception("desired callback failed")

        for a in self.agent_names:
            self._publishers[a] = s.declare_publisher(f"{pre}/{a}/safe", encoding=zenoh.Encoding.APPLICATION_JSON)
        self._entities += [
            s.declare_queryable(f"{pre}/*/filter", on_filter),
            s.declare_queryable(f"{pre}/status", on_status),
            s.declare_queryable(f"{pre}/reset", on_reset),
            s.declare_queryable(f"{pre}/*/reset", on_reset),
            s.declare_subscriber(f"{pre}/*/state", on_state),
            s.declare_subscriber(f"{pre}/*/desired", on_desired),
        ]
        self.watchdog.start()
        self._started = time.monotonic()
        # the token last: its presence means every declaration above is in place
        self._token = s.liveliness().declare_token(f"{pre}/alive")
        return self

    def stop(self):
        """Withdraw the token first, then everything else; idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        for obj in [self._token] + self._entities[::-1] + list(self._publishers.values()):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.watchdog.stop()
        if self._session is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass

    def describe(self) -> dict:
        return {"service": self.cfg.name, "scenario": str(getattr(self.scenario, "name", "?")), "agents": self.agent_names,
                "mode": self.cfg.zenoh.mode, "listen": self.cfg.zenoh.listen, "connect": self.cfg.zenoh.connect,
                "key_prefix": self.prefix}


def serve_forever(server: RTAServer, stop_event: threading.Event) -> None:
    server.start()
    print("READY " + json.dumps(server.describe()), flush=True)
    try:
        while not stop_event.wait(0.2):
            pass
    finally:
        server.stop()
        print("STOPPED", flush=True)
        sys.stdout.flush()

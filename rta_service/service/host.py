"""The service host: every decision of the RTA service, with no transport in it.

Design: **host = logic, transport = Zenoh, keyexpr = names.**

- The :class:`ServiceHost` (this module) owns the per-agent filters
  (:class:`~rta_service.service.agent.AgentRuntime`), the seq/t rules, the state
  assembly and the watchdog (:mod:`~rta_service.service.streams`), the fail-safe
  commands (:mod:`~rta_service.service.fail_safe`), the counters and the status.
  It takes each message as ``(agent, payload bytes, encoding)`` and returns the
  reply bytes; it never raises into its caller and imports no transport.
- A transport (today :class:`~rta_service.service.zenoh_transport.ZenohTransport`)
  receives messages, reads the agent from the key they arrived on
  (:mod:`~rta_service.service.keyexpr`), calls the host, and sends back what the
  host returns. What the host sends unasked (the ``safe`` stream, the watchdog's
  fail-safe, stream ``error`` messages) goes out through the :class:`Outlet` the
  transport attaches (:meth:`ServiceHost.attach`).

A future transport, e.g. a MAVLink bridge, plugs in the same way: decode the
vehicle's messages into the protocol's requests (``protocol.filter_request``,
the state and desired messages), call :meth:`ServiceHost.handle_filter` /
:meth:`~ServiceHost.handle_state` / :meth:`~ServiceHost.handle_desired`, encode
the reply for the vehicle, and implement :class:`Outlet` to deliver the safe
commands. Several transports may share one host (each agent's lock serializes
its decisions); only one outlet is attached at a time.

Threading: transports call the host from their own threads. Each agent's filter
object (and its seq/t bookkeeping) is guarded by that agent's lock; no
exception ever leaves a ``handle_*`` method (it becomes an error reply or an
error message, and is counted). The desired command is never passed through
unchecked: if the filter raises unexpectedly the reply carries the agent's
backup action (or, when that cannot be computed, the fail-safe command) with
``fallback = "internal_error"``.

Audit (docs/audit.md): every decision, reset and refused request is handed to the audit log
(:mod:`~rta_service.service.audit`) under the agent's lock, so each agent's records are in the
order of its decisions; the log copies what it keeps into a row at once (no lock, no I/O:
:mod:`~rta_service.service.audit_rows`); encoding and I/O are the writer thread's.
"""

from __future__ import annotations

import collections
import logging
import os
import time
from typing import Any, Protocol

import numpy as np

from rta_service.service import audit_format as AF
from rta_service.service import gc_freeze
from rta_service.service import protocol as P
from rta_service.service.agent import AgentRuntime, check_time
from rta_service.service.audit import AuditLog, NullAudit, header_for
from rta_service.service.config import ServiceConfig, check_against_scenario
from rta_service.service.fail_safe import FailSafeCommands, control_bounds, within
from rta_service.service.layout import state_layout
from rta_service.service.scenario import Scenario, shared_slice, slice_len
from rta_service.service.streams import StateAssembler, Watchdog

log = logging.getLogger("rta_service.service")

try:
    from rta_service import InvalidInputError  # type: ignore[attr-defined]
except ImportError:  # core not importable: only the demo's own class can be raised
    InvalidInputError = None  # type: ignore[assignment]


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("rta-service")
    except Exception:  # noqa: BLE001
        return "unknown"


class Outlet(Protocol):
    """Where the host's unasked messages go (implemented by a transport)."""

    def publish_safe(self, agent: str, body: bytes, encoding: str) -> bool:
        """Send a ``safe`` message (an encoded reply); True if it went out."""

    def publish_error(self, agent: str, body: bytes) -> None:
        """Send a stream ``error`` message (a JSON error payload)."""

    def instance_id(self) -> str | None:
        """This instance's id on the transport (the status' ``instance.zid``), if any."""

    def replica(self) -> dict | None:
        """This instance's replica role (the status' ``replica``), or None where there are no replicas."""


class NullOutlet:
    """No transport attached: unasked messages are dropped (and not counted as published)."""

    def publish_safe(self, agent: str, body: bytes, encoding: str) -> bool:
        return False

    def publish_error(self, agent: str, body: bytes) -> None:
        return None

    def instance_id(self) -> str | None:
        return None

    def replica(self) -> dict | None:
        return None


class ServiceHost:
    """One filter per agent of a scenario, served to whatever transport calls it."""

    def __init__(self, scenario: Scenario, cfg: ServiceConfig):
        self.scenario = scenario
        self.cfg = cfg
        self.agent_names = check_against_scenario(cfg, scenario)
        self.state_dim = int(scenario.state_dim)
        self.control_dim = int(scenario.control_dim)
        self.shared = shared_slice(scenario)
        self.agents: dict[str, AgentRuntime] = {}
        for a in self.agent_names:
            rta = scenario.make_filter(a, kind=cfg.filter_kind, **cfg.filter_options)
            self.agents[a] = AgentRuntime(a, rta, cfg.deadline_for(a))
        self.fail_safes = FailSafeCommands(scenario, cfg.fail_safe, self.state_dim, self.control_dim)
        self.assembler = StateAssembler(self.state_dim, dict(scenario.agent_slices), self.shared, self.agent_names)
        # every part a decision uses (each agent's slice, the shared entries) has its own deadline
        self.part_deadlines = {part: cfg.part_deadline(part) for part in self.assembler.parts()}
        self.watchdog = Watchdog(self.assembler, {a: r.deadline for a, r in self.agents.items()},
                                 cfg.watchdog_period, self._on_stale)
        self._bounds: dict[str, tuple[list, list]] = {}  # agent -> its filter's control bounds (decide)
        self.service_errors = collections.Counter()  # errors not attributable to a served agent
        self._last_desired_seq: dict[str, int] = {}
        self.outlet: Outlet = NullOutlet()
        self._started: float | None = None
        self._frozen = False  # holds gc_freeze between start() and stop()
        self.layout = state_layout(scenario, self.agents, cfg.fail_safe)  # static: built once
        # last: a path that cannot be opened is a start-up error once the filters are known to build
        self.audit = (AuditLog(cfg.audit, header_for(cfg, scenario, self.agent_names, _package_version()))
                      if cfg.audit.path else NullAudit())

    def attach(self, outlet: Outlet) -> None:
        """Send the unasked messages (safe, watchdog, stream errors) through ``outlet``."""
        self.outlet = outlet
        self.audit.bind(lambda: (outlet.instance_id(), outlet.replica()))

    def _record(self, kind: str, op: str, agent: str, seq=None, t=None, x=None, u_des=None, dt=None,
                reply: dict | None = None, code: str | None = None, message: str | None = None) -> None:
        """Hand one record to the audit log: it copies what it keeps at once (``audit_rows``), so
        nothing of the request or the reply is held after this returns."""
        self.audit.put((kind, op, agent, seq, t, x, u_des, dt, reply, code, message, time.time()))

    # ------------------------------------------------------------------ fail-safe commands
    def fail_safe_u(self, agent: str, x: np.ndarray | None) -> np.ndarray:
        """The fail-safe command, always within the agent filter's control bounds."""
        return self.fail_safes.fail_safe(agent, x, getattr(self.agents.get(agent), "rta", None))

    def internal_error_u(self, rt: AgentRuntime, x) -> np.ndarray:
        """The command for an internal error (the backup action, else the fail-safe)."""
        return self.fail_safes.internal_error(rt.name, rt.rta, x)

    # ------------------------------------------------------------------ request / reply
    def _run_filter(self, rt: AgentRuntime, seq: int, t: float, x, u_des, dt, payload: bytes | None, t0: float,
                    op: str = AF.OP_FILTER) -> dict:
        """Checks seq/t, runs the filter, updates counters. Caller holds rt.lock.
        Raises ProtocolError for rejected requests."""
        now = time.monotonic()
        replay = rt.replay_or_check(seq, t, payload, now)
        if replay is not None:
            self._record(AF.RETRY, op, rt.name, seq, t, x, u_des, dt, replay)
            return replay
        reply = self.decide(rt, seq, x, u_des, dt)
        rt.accept(seq, t, payload, now)
        rt.requests += 1
        if reply["intervening"]:
            rt.interventions += 1
        if reply["fallback"] is not None:
            rt.fallbacks += 1
        lat = (time.perf_counter() - t0) * 1e6
        reply["latency_us"] = lat
        rt.latencies.append(lat)
        rt.last_reply = reply
        self._record(AF.DECIDE, op, rt.name, seq, t, x, u_des, dt, reply)
        return reply

    def decide(self, rt: AgentRuntime, seq: int, x, u_des, dt) -> dict:
        """The filter's decision on ``(x, u_des, dt)`` as a reply (``latency_us`` 0), the backup or
        fail-safe when the filter raises unexpectedly; raises ``invalid_input``. Caller holds rt.lock.
        Replay (:mod:`~rta_service.service.replay`) recomputes a recorded decision with this."""
        try:
            result = rt.rta.filter(x, u_des, dt)
            reply = P.result_to_reply(seq, result, 0.0)
            u = reply["u"]
            bounds = self._bounds.get(rt.name)
            if bounds is None:  # static per filter: built once
                bounds = self._bounds[rt.name] = control_bounds(rt.rta, self.control_dim)
            # a served filter's word is checked, not trusted (a user's own filter, serve --filter)
            if len(u) != self.control_dim or not within(u, *bounds):
                raise RuntimeError(f"filter returned a command that is not finite or not within its bounds {u!r}")
        except Exception as exc:  # noqa: BLE001
            if InvalidInputError is not None and isinstance(exc, InvalidInputError):
                raise P.ProtocolError(P.E_INVALID_INPUT, str(exc)) from None
            if type(exc).__name__ == "InvalidInputError":
                raise P.ProtocolError(P.E_INVALID_INPUT, str(exc)) from None
            log.exception("filter for %s raised; replying with the fail-safe", rt.name)
            rt.count_error(P.E_INTERNAL)
            reply = P.fail_safe_reply(seq, self.internal_error_u(rt, x), P.FALLBACK_INTERNAL)
        return reply

    def handle_filter(self, agent: str, payload: bytes, encoding: Any) -> tuple[bool, bytes, str]:
        """Serve one filter request: (ok, reply bytes, encoding). Never raises.

        ``encoding``: the request's encoding (a string such as ``"application/msgpack"``,
        or None for JSON); the reply is in the same encoding. Not ok: an error payload."""
        t0 = time.perf_counter()
        enc = P.JSON
        rt = req = None
        try:
            enc = P.normalize_encoding(encoding)
            rt = self.agents.get(agent)
            if rt is None:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {agent!r} is not served here (agents: {', '.join(self.agent_names)})")
            req = P.decode_filter_request(payload, enc, self.state_dim, self.control_dim)
            with rt.lock:
                reply = self._run_filter(rt, req.seq, req.t, req.x, req.u_des, req.dt, payload, t0)
            return True, P.encode_reply(reply, enc, strict_json=req.strict_json), enc
        except P.ProtocolError as exc:
            self._count_error(rt, exc.code)
            self._record_refused(AF.OP_FILTER, agent, req, exc.code, exc.message)
            return False, P.error_payload(exc.code, exc.message, enc), enc
        except Exception as exc:  # noqa: BLE001 - never escape
            log.exception("unexpected failure serving %s", agent)
            self._count_error(rt, P.E_INTERNAL)
            self._record_refused(AF.OP_FILTER, agent, req, P.E_INTERNAL, f"{type(exc).__name__}: {exc}")
            return False, P.error_payload(P.E_INTERNAL, f"{type(exc).__name__}: {exc}", enc), enc

    def handle_team_filter(self, payload: bytes, encoding: Any) -> tuple[bool, bytes, str]:
        """Serve one team request (several agents, one query; :mod:`~rta_service.service.team_requests`):
        (ok, reply bytes, encoding); not ok: the whole request was refused. Never raises."""
        team = self.__dict__.get("team_requests")
        if team is None:  # built at the first team request; setdefault: one per host, whatever thread
            from rta_service.service.team_requests import TeamRequests

            team = self.__dict__.setdefault("team_requests", TeamRequests(self))
        return team.handle(payload, encoding)

    def _record_refused(self, op: str, agent: str, req, code: str, message: str) -> None:
        """A refused request's record: its fields as far as it was decoded (``req``: None before)."""
        if req is None:
            self._record(AF.REFUSED, op, agent, code=code, message=message)
        else:
            self._record(AF.REFUSED, op, agent, req.seq, req.t, getattr(req, "x", None), req.u_des, req.dt,
                         code=code, message=message)

    def _count_error(self, rt: AgentRuntime | None, code: str):
        if rt is None:
            self.service_errors[code] += 1
        else:
            rt.count_error(code)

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
            if last is not None:
                check_time(upd.t, last, self.assembler.age(agent), "state t")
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
        publish the safe command (or the flagged fail-safe); returns the reply
        (None for a rejected message). Never raises."""
        t0 = time.perf_counter()
        rt = self.agents.get(agent)
        enc = P.JSON
        cmd = None
        try:
            enc = P.normalize_encoding(encoding)
            if rt is None:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {agent!r} is not served here")
            cmd = P.parse_desired(P.loads(payload, enc), self.control_dim)
            self.watchdog.arm(agent)
            x = self.assembler.full_state()
            now = time.monotonic()
            with rt.lock:
                stale = [] if x is None else self.assembler.stale_parts(self.part_deadlines, now)
                # own part stale: the watchdog's case; another part stale: stale_state
                reason = (P.FALLBACK_NO_STATE if x is None
                          else P.FALLBACK_WATCHDOG if not self.assembler.is_fresh(agent, rt.deadline, now)
                          else P.FALLBACK_STALE if stale else None)
                if reason is not None:
                    if reason == P.FALLBACK_STALE:
                        rt.stale_state += 1
                    xs = x if x is not None else self.assembler.latest()
                    reply = P.fail_safe_reply(cmd.seq, self.fail_safe_u(agent, xs), reason,
                                              (time.perf_counter() - t0) * 1e6, stale=None if x is None else stale)
                    rt.requests += 1
                    rt.fallbacks += 1
                    rt.interventions += 1
                    self._record(AF.FAIL_SAFE, AF.OP_DESIRED, agent, cmd.seq, cmd.t, xs, cmd.u_des, cmd.dt, reply)
                else:
                    reply = self._run_filter(rt, cmd.seq, cmd.t, x, cmd.u_des, cmd.dt, None, t0, AF.OP_DESIRED)
            self._last_desired_seq[agent] = cmd.seq  # only an accepted desired: a refused one changes nothing
            self._publish_safe(agent, reply, enc, cmd.strict_json)
            return reply
        except P.ProtocolError as exc:
            self._count_error(rt, exc.code)
            self._publish_error(agent, exc.code, exc.message)
            self._record_refused(AF.OP_DESIRED, agent, cmd, exc.code, exc.message)
            return None
        except Exception as exc:  # noqa: BLE001 - logged with its traceback, counted, never fatal
            log.exception("unexpected failure handling desired of %s", agent)
            self._count_error(rt, P.E_INTERNAL)
            self._record_refused(AF.OP_DESIRED, agent, cmd, P.E_INTERNAL, f"{type(exc).__name__}: {exc}")
            return None

    def _on_stale(self, agent: str, age: float):
        """The watchdog's callback: the agent's own part is past its deadline."""
        rt = self.agents[agent]
        x = self.assembler.latest()
        seq = self._last_desired_seq.get(agent, -1)
        reply = P.fail_safe_reply(seq, self.fail_safe_u(agent, x), P.FALLBACK_WATCHDOG,
                                  stale=self.assembler.stale_parts(self.part_deadlines))
        with rt.lock:
            rt.watchdog += 1
            rt.fallbacks += 1
            self._record(AF.WATCHDOG, AF.OP_WATCHDOG, agent, seq, x=x, reply=reply)
        self._publish_safe(agent, reply, P.JSON)

    def _publish_safe(self, agent: str, reply: dict, enc: str, strict_json: bool = False):
        try:
            if self.outlet.publish_safe(agent, P.encode_reply(reply, enc, strict_json=strict_json), enc):
                self.agents[agent].safe_published += 1
        except Exception:  # noqa: BLE001
            log.exception("publishing safe command for %s failed", agent)

    def _publish_error(self, agent: str, code: str, message: str):
        try:
            self.outlet.publish_error(agent, P.error_payload(code, message))
        except Exception:  # noqa: BLE001 - a lost error report is not worth a log line per message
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
            "limits": {"seq_max": P.SEQ_MAX, "t_abs_max": P.T_ABS_MAX, "t_step_max": P.T_STEP_MAX},
            "layout": self.layout,
            "instance": {"pid": os.getpid(), "zid": self.outlet.instance_id()},
            "replica": self.outlet.replica(),
            "uptime_s": 0.0 if self._started is None else time.monotonic() - self._started,
            "counters": {a: r.counters() for a, r in self.agents.items()},
            "service_errors": dict(self.service_errors),
            "streaming": {"armed": sorted(self.watchdog.armed()), "missing": self.assembler.missing()},
            "audit": self.audit.status(),
        }

    def handle_status(self) -> tuple[bool, bytes]:
        """The status reply (strict JSON: a non-finite number, e.g. an unbounded control bound,
        is null): (ok, body). Never raises."""
        try:
            return True, P.dumps_strict(self.status())
        except Exception as exc:  # noqa: BLE001
            return False, P.error_payload(P.E_INTERNAL, str(exc))

    def reset(self, agents: list[str] | None = None) -> list[str]:
        """Reset the filter state and the seq/t bookkeeping of ``agents`` (None or empty: all),
        requests and streams alike (the agents' state-part time stamps: their next state may
        start a new clock), and disarm their watchdog; raises ``unknown_agent`` (resetting nothing)."""
        names = self.agent_names if not agents else agents
        for a in names:
            if a not in self.agents:
                raise P.ProtocolError(P.E_UNKNOWN_AGENT, f"agent {a!r} is not served here")
        for a in names:
            rt = self.agents[a]
            with rt.lock:
                rt.reset()
                self._last_desired_seq.pop(a, None)
                self._record(AF.RESET, AF.OP_RESET, a)
            self.watchdog.disarm(a)
        # every part's time stamps when all are reset (also parts of agents served elsewhere)
        self.assembler.forget_times(None if not agents else names)
        return list(names)

    def forget_state(self) -> None:
        """Drop every assembled state part: the next streamed decision needs each part sent again
        (until then: ``no_state``). For a replica that starts leading (docs/operations.md)."""
        self.assembler.forget_parts()

    def check_reset_payload(self, payload: bytes | None, encoding: Any = None) -> None:
        """A reset acts only on ``{"v": 1}``; raises the payload's error code otherwise (an empty
        payload: ``decode_error``)."""
        P.check_version(P.loads(payload or b"", P.normalize_encoding(encoding)))

    def handle_reset(self, agents: list[str] | None, payload: bytes | None, encoding: Any = None) -> tuple[bool, bytes]:
        """The reset reply (JSON) to a query on an exact reset key: (ok, body). Never raises.
        The transport calls it only for a query without wildcards (``keyexpr.is_wildcard``)."""
        try:
            self.check_reset_payload(payload, encoding)
            done = self.reset(agents)
            return True, P.dumps({"v": P.PROTOCOL_VERSION, "reset": done})
        except P.ProtocolError as exc:
            self.service_errors[exc.code] += 1
            self._record(AF.REFUSED, AF.OP_RESET, ",".join(agents or ()) or "*", code=exc.code, message=exc.message)
            return False, P.error_payload(exc.code, exc.message)
        except Exception as exc:  # noqa: BLE001
            return False, P.error_payload(P.E_INTERNAL, str(exc))

    # ------------------------------------------------------------------ lifecycle
    def warmup(self):
        """Compile every filter and exercise the whole request path once, then reset (unaudited:
        the log starts with the filters as they are after it, i.e. reset)."""
        audit, self.audit = self.audit, NullAudit()
        try:
            self._warmup()
        finally:
            self.audit = audit

    def _warmup(self):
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
            rt.clear_counters()
        P.dumps_strict(self.status())

    def start(self):
        """Start the watchdog and the uptime clock (the transport calls this once its
        subscriptions are in place), and freeze the start-up objects (:mod:`~rta_service.service.gc_freeze`)."""
        if not self._frozen:
            self._frozen = True
            gc_freeze.hold()
        self.audit.start()
        self.watchdog.start()
        self._started = time.monotonic()

    def stop(self):
        """Stop the watchdog, then drain, fsync and close the audit log (nothing queued is lost)."""
        self.watchdog.stop()
        self.audit.close()
        if self._frozen:
            self._frozen = False
            gc_freeze.release()

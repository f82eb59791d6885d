"""Team requests: one query decides for several agents at once (docs/protocol.md, "Team requests").

A team request on ``rta/<svc>/team/filter`` carries the shared part once (``seq``, ``t``, ``dt``,
the full state ``x``) and one entry per agent (``u_des``, optionally its own ``seq``)::

    {"v": 1, "seq": 17, "t": 17.0, "dt": 1.0, "x": [31 numbers],
     "agents": {"deputy1": {"u_des": [3 numbers]}, "deputy2": {"u_des": [...], "seq": 40}}}

and the reply ``{"v", "seq", "agents", "vmapped", "latency_us"}`` one entry per named agent, each
exactly what a single request of that agent would have been answered (a reply or an error object).

Rules (the single request's, per agent): a bad **shared** part (decoding, ``v``, ``seq``, ``t``,
``x``, ``dt``, ``agents``) refuses the whole request with its error code; anything about one agent
(unknown, a bad entry or ``u_des``, its seq/t rules, ``invalid_input``) is that agent's error entry
and changes nothing of the others. A non-finite ``u_des`` (NaN/inf) is answered with the agent's
**fail-safe command** (``status: "fail_safe"``, ``fallback: "nonfinite"``, counted as an error
``nonfinite`` and a fallback), not decided and not accepted (its seq may be sent again). Each
agent's seq/t bookkeeping is its own (shared with its single requests and streams); an exact
repeat of the whole team request answers each agent's cached reply.

How it is computed: the decided agents are grouped by filter construction (agents whose filters
share one compiled program, ``with_params`` copies, and hold no host simulator); a group of two or
more is decided by one call of the vmapped team program (:class:`~rta_service.filters.team.TeamFilter`
over the whole group: a request naming part of a group runs the group's one program, compiled at
its first use, with the other members' rows discarded and their filter state untouched); any other
agent by its own filter (:meth:`ServiceHost.decide`). The team program is compiled on a thread at
the group's first team request (seconds; no start-up cost for a service that gets none): until it
is ready the group is decided agent by agent, with the same bits. The reply's ``vmapped`` says how
many agents a team program decided; each call is one ``team`` audit record, which replay recomputes
with the group's TeamFilter (docs/audit.md). Every command is checked: finite, of the control size and within
the agent filter's bounds, else the agent gets the internal-error fail-safe (a team program's rows
checked and decoded over the whole batch with numpy, not agent by agent). Agents' locks are taken
in the host's agent order (one order for every team request; the other paths take one lock).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rta_service.service import audit_format as AF
from rta_service.service import protocol as P
from rta_service.service.fail_safe import control_bounds

log = logging.getLogger("rta_service.service")

_PLAIN_NUMBERS = frozenset((float, int))  # exact types, as protocol.get_vector checks (bool is not a number)
AGENTS_MAX = 4096  # entries a team request may name (more: the whole request is out_of_range)
FALLBACK_NONFINITE = "nonfinite"  # the fallback of a fail-safe answered for a non-finite u_des


@dataclass(frozen=True)
class TeamRequest:
    seq: int
    t: float
    x: np.ndarray
    dt: float
    entries: dict  # agent name -> its raw entry (checked per agent)
    strict_json: bool = False


def parse_team_request(obj: Any, state_dim: int) -> TeamRequest:
    """The shared part of a decoded team request; raises ProtocolError (the whole request's error)."""
    P.check_version(obj)
    seq = P.get_seq(obj)
    t = P.get_time(obj)
    x = P.get_vector(obj, "x", state_dim)
    dt = P.get_float(obj, "dt")
    if dt <= 0.0:
        raise P.ProtocolError(P.E_DT, f"dt must be > 0, got {dt}")
    entries = obj.get("agents")
    if entries is None:
        raise P.ProtocolError(P.E_MISSING, "missing field 'agents' (an object: agent name -> {\"u_des\": [...]})")
    if not isinstance(entries, dict):
        raise P.ProtocolError(P.E_TYPE, f"field 'agents' must be an object (agent name -> entry), got {type(entries).__name__}")
    if not 1 <= len(entries) <= AGENTS_MAX:
        raise P.ProtocolError(P.E_LENGTH, f"field 'agents' has {len(entries)} entries, expected 1 to {AGENTS_MAX}")
    bad = next((k for k in entries if not isinstance(k, str)), None)
    if bad is not None:
        raise P.ProtocolError(P.E_TYPE, f"field 'agents' has a key that is not a name: {P.show(bad)}")
    return TeamRequest(seq, t, x, dt, entries, P.get_flag(obj, "strict_json"))


def team_request(seq: int, t: float, x, u_des: dict, dt: float, seqs: dict | None = None) -> dict:
    """A team request message (client side): ``u_des`` agent -> command; ``seqs`` optional per-agent seq."""
    seqs = seqs or {}
    agents = {}
    for name, u in u_des.items():
        entry = {"u_des": np.asarray(u, dtype=np.float64).ravel().tolist()}
        if name in seqs:
            entry["seq"] = int(seqs[name])
        agents[str(name)] = entry
    return {"v": P.PROTOCOL_VERSION, "seq": int(seq), "t": float(t),
            "x": np.asarray(x, dtype=np.float64).ravel().tolist(), "dt": float(dt), "agents": agents}


def parse_team_reply(obj: Any, agents) -> dict:
    """Check a team reply (client side): every agent asked for is there, each entry a reply that
    :func:`protocol.parse_reply` accepts or an error object. Returns ``{agent: entry}``; raises
    ProtocolError (fail closed: a missing agent or a malformed command is never handed on)."""
    P.check_version(obj)
    P.get_int(obj, "seq")
    got = obj.get("agents")
    if not isinstance(got, dict):
        raise P.ProtocolError(P.E_TYPE, f"team reply field 'agents' must be an object, got {P.show(got)}")
    missing = [a for a in agents if a not in got]
    if missing:
        raise P.ProtocolError(P.E_MISSING, f"team reply lacks the agents {missing}")
    out = {}
    for a in agents:
        entry = got[a]
        if isinstance(entry, dict) and "error" in entry:
            if not isinstance(entry["error"], str):
                raise P.ProtocolError(P.E_TYPE, f"team reply entry {a!r}: 'error' must be a code")
            out[a] = entry
        else:
            out[a] = P.parse_reply(entry)
    return out


@dataclass
class _Member:
    """One agent's part of a team request, as it goes through the checks."""

    name: str
    rt: Any
    seq: int
    u_des: np.ndarray
    nonfinite: str | None = None  # the message, when u_des is not finite (the fail-safe case)
    entry: dict | None = None  # what the reply says for this agent (once known)
    finite: bool = False  # its entry is a team program's decision whose u and values are all finite
    team: tuple | None = None  # the group's agents when its team program decided this one (one team audit record)


def _error_entry(code: str, message: str) -> dict:
    return {"v": P.PROTOCOL_VERSION, "error": code, "message": P.bounded(message)}


class TeamRequests:
    """The host side of team requests: one per :class:`~rta_service.service.host.ServiceHost`."""

    def __init__(self, host: Any):
        self.host = host
        self._teams: dict[int, Any] = {}  # group key -> its compiled TeamFilter over the group's agents
        self._team_locks: dict[int, threading.Lock] = {}  # group key -> guards its TeamFilter's state buffer
        self._compiling: set[int] = set()
        self._lock = threading.Lock()
        self._bounds: dict[str, tuple[list, list]] = {}  # agent -> its filter's control bounds, as floats
        self._groups = self._group_agents()
        self._order = {a: i for i, a in enumerate(host.agent_names)}  # the one order agents' locks are taken in
        self._rows = {k: {a: i for i, a in enumerate(names)} for k, names in set(self._groups.values())}
        self._in_order = {k: list(range(len(names))) for k, names in set(self._groups.values())}
        self._group_bounds: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # group key -> (lo, hi), (N, m)
        for key, _ in self._groups.values():
            self._team_locks.setdefault(key, threading.Lock())

    # ------------------------------------------------------------------ groups
    def _group_agents(self) -> dict[str, tuple[int, tuple[str, ...]]]:
        """agent -> (group key, the group's agents in host order) for agents a team program may decide."""
        by_key: dict[int, list[str]] = {}
        for name in self.host.agent_names:
            filt = self.host.agents[name].rta
            programs = getattr(filt, "_programs", None)
            if programs is None or getattr(filt, "runs_host_simulator", True) or not hasattr(filt, "_flat"):
                continue  # not a library filter, or one holding a simulator: decided alone
            by_key.setdefault(id(programs), []).append(name)
        return {a: (k, tuple(names)) for k, names in by_key.items() if len(names) > 1 for a in names}

    def _build(self, key: int, names: tuple[str, ...], x: np.ndarray, dt: float):
        """The group's team program, compiled (its step and deferred fallback) on a filter state of its own."""
        from rta_service.filters.team import TeamFilter

        filts = [self.host.agents[a].rta for a in names]
        team = TeamFilter(filts[0], [f.params for f in filts], names)
        team.filter(x, np.zeros((len(names), self.host.control_dim)), dt)
        team.reset()
        return team

    def _compile(self, key: int, names: tuple[str, ...], x: np.ndarray, dt: float) -> None:
        try:
            self._teams[key] = self._build(key, names, x, dt)
        except Exception:  # noqa: BLE001 - the group is decided agent by agent, as before
            log.exception("the team program of %s does not build; its agents are decided one by one", names)

    def warmup(self, x: np.ndarray, dt: float) -> None:
        """Compile every group's team program now (tests, benchmarks; the service compiles it in the
        background at the first team request, deciding agent by agent meanwhile)."""
        for key, names in set(self._groups.values()):
            with self._lock:
                self._compiling.add(key)
            if key not in self._teams:
                self._compile(key, names, x, dt)

    def _ready(self, key: int, names: tuple[str, ...], req: TeamRequest):
        """The group's compiled team program, or None while it compiles (started here, once, on a thread:
        a first team request must not wait seconds for a compilation)."""
        team = self._teams.get(key)
        if team is not None:
            return team
        with self._lock:
            if key in self._compiling:
                return None
            self._compiling.add(key)
        threading.Thread(target=self._compile, args=(key, names, req.x.copy(), req.dt), daemon=True,
                         name=f"rta-team-compile-{len(names)}").start()
        return None

    # ------------------------------------------------------------------ the request
    def handle(self, payload: bytes, encoding: Any) -> tuple[bool, bytes, str]:
        """Serve one team request: (ok, reply bytes, encoding). Never raises; not ok: the whole
        request was refused (an error payload)."""
        t0 = time.perf_counter()
        host, enc, req = self.host, P.JSON, None
        try:
            enc = P.normalize_encoding(encoding)
            req = parse_team_request(P.loads(payload, enc), host.state_dim)
            entries, vmapped, finite = self._serve(req, payload, t0)
            lat = (time.perf_counter() - t0) * 1e6
            reply = {"v": P.PROTOCOL_VERSION, "seq": req.seq, "agents": entries, "vmapped": vmapped, "latency_us": lat}
            if req.strict_json and enc == P.JSON:
                return True, P.dumps_strict(reply, listed=True), enc
            # the fast JSON encoder only when no float is NaN/inf (msgpack writes any float)
            return True, P.dumps(reply, enc, finite=enc == P.JSON and _all_finite(entries, lat, finite)), enc
        except P.ProtocolError as exc:
            return self._refuse(req, exc.code, exc.message, enc)
        except Exception as exc:  # noqa: BLE001 - never escape
            log.exception("unexpected failure serving a team request")
            return self._refuse(req, P.E_INTERNAL, f"{type(exc).__name__}: {exc}", enc)

    def _refuse(self, req, code: str, message: str, enc: str) -> tuple[bool, bytes, str]:
        self.host.service_errors[code] += 1
        names = ",".join(req.entries) if req is not None else "*"
        self.host._record(AF.REFUSED, AF.OP_TEAM, names, code=code, message=message)
        return False, P.error_payload(code, message, enc), enc

    def _serve(self, req: TeamRequest, payload: bytes, t0: float) -> tuple[dict, int]:
        members, entries = self._members(req)
        order = self._order
        members.sort(key=lambda m: order[m.name])
        held = []
        try:
            for m in members:
                m.rt.lock.acquire()
                held.append(m.rt.lock)
            now = time.monotonic()
            todo = [m for m in members if self._check(m, req, payload, now)]
            vmapped = self._decide([m for m in todo if m.nonfinite is None], req)
            lat = (time.perf_counter() - t0) * 1e6
            for m in todo:
                self._finish(m, req, payload, now, lat)
            if vmapped and self.host.audit.enabled:  # one team record per team program call (docs/audit.md)
                AF.put_team_records(self.host._record, todo, req, lat)
        finally:
            for lock in reversed(held):
                lock.release()
        for m in members:
            entries[m.name] = m.entry
        finite = {m.name for m in members if m.finite}
        return {name: entries[name] for name in req.entries}, vmapped, finite  # the request's order

    def _members(self, req: TeamRequest) -> tuple[list[_Member], dict[str, dict]]:
        """Every entry checked: (members to decide, {agent: its error entry}). The usual entry (a
        served agent, ``{"u_des": [m plain numbers]}`` and no own seq) is checked with the others in
        one numpy pass; any other, or one that pass finds not finite, by :meth:`_member` alone (the
        same checks and error entries, one by one)."""
        agents, m = self.host.agents, self.host.control_dim
        usual, rest = [], []
        for name, raw in req.entries.items():
            rt = agents.get(name)
            v = raw.get("u_des") if type(raw) is dict and rt is not None and "seq" not in raw else None
            if type(v) is list and len(v) == m and _PLAIN_NUMBERS.issuperset(map(type, v)):
                usual.append((name, rt, v))
            else:
                rest.append((name, raw))
        members: list[_Member] = []
        if usual:
            try:
                U = np.array([v for _, _, v in usual], dtype=np.float64).reshape(len(usual), m)
            except OverflowError:  # an integer literal beyond float64: each alone says which
                U = None
            if U is None:
                rest += [(name, req.entries[name]) for name, _, _ in usual]
            else:
                finite = np.isfinite(U).all(axis=1).tolist()
                for (name, rt, _), u, ok in zip(usual, U, finite):
                    if ok:
                        members.append(_Member(name, rt, req.seq, u))
                    else:  # the non-finite case (the fail-safe) and its message: as one by one
                        rest.append((name, req.entries[name]))
        entries: dict[str, dict] = {}
        for name, raw in rest:
            got = self._member(req, name, raw)
            if isinstance(got, dict):
                entries[name] = got
            else:
                members.append(got)
        return members, entries

    def _member(self, req: TeamRequest, name: str, raw: Any) -> _Member | dict:
        """The agent's checked entry, or its error entry (counted and audited)."""
        host = self.host
        rt = host.agents.get(name)
        if rt is None:
            msg = f"agent {name!r} is not served here (agents: {', '.join(host.agent_names)})"
            host.service_errors[P.E_UNKNOWN_AGENT] += 1
            host._record(AF.REFUSED, AF.OP_TEAM, name, req.seq, req.t, req.x, None, req.dt,
                         code=P.E_UNKNOWN_AGENT, message=msg)
            return _error_entry(P.E_UNKNOWN_AGENT, msg)
        seq, u_des = req.seq, None
        try:
            if not isinstance(raw, dict):
                raise P.ProtocolError(P.E_TYPE, f"agents.{name} must be an object {{\"u_des\": [...]}}, got {type(raw).__name__}")
            if "seq" in raw:
                seq = P.get_seq(raw)
            try:
                u_des = P.get_vector(raw, "u_des", host.control_dim)
            except P.ProtocolError as exc:
                if exc.code != P.E_NONFINITE:
                    raise
                return _Member(name, rt, seq, np.asarray(raw["u_des"], dtype=np.float64), nonfinite=exc.message)
        except P.ProtocolError as exc:
            rt.count_error(exc.code)
            host._record(AF.REFUSED, AF.OP_TEAM, name, seq, req.t, req.x, u_des, req.dt, code=exc.code, message=exc.message)
            return _error_entry(exc.code, f"agents.{name}: {exc.message}")
        return _Member(name, rt, seq, u_des)

    def _check(self, m: _Member, req: TeamRequest, payload: bytes, now: float) -> bool:
        """The agent's seq/t rules (caller holds its lock): False when its entry is already known
        (a cached retry, or a refusal)."""
        try:
            cached = m.rt.replay_or_check(m.seq, req.t, payload, now)
        except P.ProtocolError as exc:
            m.rt.count_error(exc.code)
            self.host._record(AF.REFUSED, AF.OP_TEAM, m.name, m.seq, req.t, req.x, m.u_des, req.dt,
                              code=exc.code, message=exc.message)
            m.entry = _error_entry(exc.code, f"agents.{m.name}: {exc.message}")
            return False
        if cached is not None:
            self.host._record(AF.RETRY, AF.OP_TEAM, m.name, m.seq, req.t, req.x, m.u_des, req.dt, cached)
            m.entry = cached
            return False
        return True

    # ------------------------------------------------------------------ deciding
    def _decide(self, members: list[_Member], req: TeamRequest) -> int:
        """Each member's decision as its entry: one team program per group of two or more, else alone.
        Returns how many the team programs decided."""
        groups: dict[int, list[_Member]] = {}
        alone = []
        for m in members:
            g = self._groups.get(m.name)
            (groups.setdefault(g[0], []) if g is not None else alone).append(m)
        vmapped = 0
        for key, part in groups.items():
            if len(part) >= 2 and self._decide_team(key, part, req):
                vmapped += len(part)
            else:
                alone.extend(part)
        for m in alone:
            m.entry = self._alone(m, req)
        return vmapped

    def _decide_team(self, key: int, part: list[_Member], req: TeamRequest) -> bool:
        """One call of the group's team program; False (nothing changed) when it cannot be used.
        The output is checked and turned into replies over the whole batch (numpy, one ``tolist``
        per field), not agent by agent."""
        names = self._groups[part[0].name][1]
        team = self._ready(key, names, req)
        if team is None:
            return False
        rows = self._rows[key]
        idx = [rows[m.name] for m in part]
        whole = len(idx) == len(names) and idx == self._in_order[key]  # the whole group, in order
        U = np.array([m.u_des for m in part], dtype=np.float64) if whole else np.zeros((len(names), self.host.control_dim))
        if not whole:
            U[idx] = [m.u_des for m in part]
        layout = team.filt._packing
        with self._team_locks[key]:  # two team requests on parts of one group share its TeamFilter
            # each agent's own filter state in (the members not asked for: theirs, their rows dropped); one copy
            team._flat = np.array([self.host.agents[a].rta._flat for a in names], dtype=np.float64)
            try:
                out = team.decide(req.x, U, req.dt)
                if not whole:
                    out = out[idx]  # the members' rows, in their order
                decoded = layout.rows(out, phi=False)  # replies carry h only
            except Exception:  # noqa: BLE001 - e.g. invalid_input: each agent alone says what it is
                log.debug("team program refused; deciding alone", exc_info=True)
                return False
            # the next states, a fresh array later calls replace and never write into (TeamFilter.decide):
            states = team._flat if whole else team._flat[idx]  # a member's row of it is its state, uncopied
        ok = self._commands_ok(key, names, idx, out[:, layout.u], layout.m).tolist()
        for j, (m, reply) in enumerate(zip(part, _replies(part, decoded, layout.constraint_names))):
            m.team = names
            if ok[j]:
                m.rt.rta._flat = states[j]
                m.entry, m.finite = reply, decoded.finite[j]
            else:  # the filter state stays as it was (the decision failed), as in host.decide
                m.entry = self._internal_error(m, req, reply["u"])
        return True

    def _commands_ok(self, key: int, names: tuple[str, ...], idx: list[int], u: np.ndarray, m: int) -> np.ndarray:
        """Per row of ``u`` (the rows ``idx`` of the group ``names``): finite, of the control size,
        within its agent filter's control bounds (the check :meth:`_command_ok` makes, over the batch)."""
        if m != self.host.control_dim:
            return np.zeros(len(idx), dtype=bool)
        bounds = self._group_bounds.get(key)
        if bounds is None:
            per_agent = [self._agent_bounds(self.host.agents[a]) for a in names]
            bounds = self._group_bounds[key] = (np.array([b[0] for b in per_agent], dtype=np.float64),
                                                np.array([b[1] for b in per_agent], dtype=np.float64))
        lo, hi = bounds[0][idx], bounds[1][idx]
        return np.isfinite(u).all(axis=1) & (u >= lo).all(axis=1) & (u <= hi).all(axis=1)

    def _alone(self, m: _Member, req: TeamRequest) -> dict:
        try:
            reply = self.host.decide(m.rt, m.seq, req.x, m.u_des, req.dt)
        except P.ProtocolError as exc:  # invalid_input
            m.rt.count_error(exc.code)
            self.host._record(AF.REFUSED, AF.OP_TEAM, m.name, m.seq, req.t, req.x, m.u_des, req.dt,
                              code=exc.code, message=exc.message)
            return _error_entry(exc.code, f"agents.{m.name}: {exc.message}")
        if not self._command_ok(m.rt, reply["u"]):
            return self._internal_error(m, req, reply["u"])
        return reply

    def _internal_error(self, m: _Member, req: TeamRequest, u) -> dict:
        log.error("filter for %s returned the command %r (not finite, or outside its bounds); the fail-safe", m.name, u)
        m.rt.count_error(P.E_INTERNAL)
        return P.fail_safe_reply(m.seq, self.host.internal_error_u(m.rt, req.x), P.FALLBACK_INTERNAL)

    def _command_ok(self, rt: Any, u: list) -> bool:
        """Finite, of the control size, within the agent filter's control bounds."""
        if len(u) != self.host.control_dim or not all(map(math.isfinite, u)):
            return False
        lo, hi = self._agent_bounds(rt)
        return all(a <= v <= b for a, v, b in zip(lo, u, hi))

    def _agent_bounds(self, rt: Any) -> tuple[list, list]:
        bounds = self._bounds.get(rt.name)
        if bounds is None:
            bounds = self._bounds[rt.name] = control_bounds(rt.rta, self.host.control_dim)
        return bounds

    def _finish(self, m: _Member, req: TeamRequest, payload: bytes, now: float, lat: float) -> None:
        """Counters, bookkeeping and the audit record of a decided (or fail-safe) member; caller holds its lock."""
        rt, host = m.rt, self.host
        if m.nonfinite is not None:  # fail closed: the fail-safe, not a decision (nothing accepted)
            m.entry = P.fail_safe_reply(m.seq, host.fail_safe_u(m.name, req.x), FALLBACK_NONFINITE, lat)
            rt.count_error(P.E_NONFINITE)
            rt.requests += 1
            rt.fallbacks += 1
            rt.interventions += 1
            host._record(AF.FAIL_SAFE, AF.OP_TEAM, m.name, m.seq, req.t, req.x, m.u_des, req.dt, m.entry,
                         code=P.E_NONFINITE, message=m.nonfinite)
            return
        reply = m.entry
        if "error" in reply:  # refused (invalid_input): already counted and audited
            return
        rt.accept(m.seq, req.t, payload, now)
        rt.requests += 1
        if reply["intervening"]:
            rt.interventions += 1
        if reply["fallback"] is not None:
            rt.fallbacks += 1
        reply["latency_us"] = lat
        rt.latencies.append(lat)
        rt.last_reply = reply
        if m.team is None:  # a team program's decisions: the group's one team record (AF.put_team_records)
            host._record(AF.DECIDE, AF.OP_TEAM, m.name, m.seq, req.t, req.x, m.u_des, req.dt, reply)


def _replies(part: list[_Member], d: Any, names: tuple[str, ...]) -> list[dict]:
    """Member ``j``'s reply from row ``j`` of decoded team output ``d`` (``DecodedRows``), for every row in
    one pass over the columns: exactly ``protocol.result_to_reply(seq, result, 0.0)`` of its ``FilterResult``."""
    v, model = P.PROTOCOL_VERSION, P.TRAJECTORY_MODEL_FALLBACK
    replies = [{"v": v, "seq": m.seq, "u": u, "intervening": iv, "active": list(act), "values": dict(zip(names, h)),
                "status": st, "fallback": fb, "latency_us": 0.0}
               for m, u, iv, act, h, st, fb in zip(part, d.u, d.intervening, d.active, d.h, d.status, d.fallback)]
    if model in d.trajectory:
        for reply, source in zip(replies, d.trajectory):
            if source == model:
                reply[P.TRAJECTORY_FIELD] = model
    return replies


def _all_finite(entries: dict, lat: float, known: set) -> bool:
    """No float of the reply is NaN/inf (``known``: the agents whose entries are already known finite)."""
    total = lat
    for a, e in entries.items():
        if "u" in e and a not in known:
            total += sum(e["u"]) + sum(e["values"].values())
    return math.isfinite(total)

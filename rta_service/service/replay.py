"""``rta-service replay LOG [LOG...]``: recompute every audited decision and report those that differ.

The logs are grouped by service run (the header's ``session``) and put in order (``file_index``);
for each run the filters are rebuilt from the header (scenario, options, filter kind, the whole
configuration) as a :class:`~rta_service.service.host.ServiceHost` with no transport and no audit
log, and every record is recomputed in record order with the host's own code
(:meth:`~rta_service.service.host.ServiceHost.decide`, ``fail_safe_u``, the agent's reset), so the
filter state (latches, backup-controller state) follows the recorded run. Compared bit for bit
(float64 by its 8 bytes): ``u``, ``values``, ``active``, ``status``, ``fallback``, ``intervening``.
Not recomputed: what depends on the service's clock or the wire bytes (``latency_us``, ``stale``,
the seq/t and decoding refusals: they are counted); an ``invalid_input`` refusal is recomputed.

Exit status: 0 every recomputed record is identical (a truncated last block, e.g. after SIGKILL,
and earlier files rotated away are reported and tolerated); 1 a record differs, or records are
missing in the middle of a run (dropped by the service, a file in between absent); 2 a log that is
not readable (damaged frame, no header, unknown format) or whose filters cannot be rebuilt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import struct
import sys
import typing
from dataclasses import dataclass
from typing import Any

import numpy as np

from rta_service.service import audit_format as F
from rta_service.service import protocol as P
from rta_service.service.config import ServiceConfig

COMPARED = ("u", "values", "active", "status", "fallback", "intervening")

EXIT_IDENTICAL, EXIT_DIFFERENT, EXIT_BAD_LOG = 0, 1, 2


@dataclass(frozen=True)
class ReplayOptions:
    logs: list[str]
    json: bool = False


def rebuild(cls, data: dict):
    """A config dataclass from its ``dataclasses.asdict`` (nested settings too); unknown keys are refused."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(data) - names
    if extra:
        raise ValueError(f"the header's config has keys this version does not know: {', '.join(sorted(extra))}")
    kw = {}
    for k, v in data.items():
        t = hints.get(k)
        kw[k] = rebuild(t, v) if dataclasses.is_dataclass(t) and isinstance(v, dict) else v
    return cls(**kw)


def same(a: Any, b: Any) -> bool:
    """Bit-identical: floats by their 8 bytes (NaN payload and the sign of zero included)."""
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack(">d", a) == struct.pack(">d", b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@contextlib.contextmanager
def _quiet_service_log():
    """A recomputed internal error logs its traceback like the service did: not in a replay's report."""
    logger = logging.getLogger("rta_service.service")
    was = logger.disabled
    logger.disabled = True
    try:
        yield
    finally:
        logger.disabled = was


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


class Run:
    """One service run's records, recomputed."""

    def __init__(self, files: list[F.LogFile], report: dict):
        self.files = files
        self.report = report
        h = files[0].header
        cfg = rebuild(ServiceConfig, dict(h["config"]))
        cfg.audit = dataclasses.replace(cfg.audit, path=None)  # replay writes no log
        from rta_service.service.host import ServiceHost
        from rta_service.service.scenario import load_scenario

        self.host = ServiceHost(load_scenario(cfg.scenario, cfg.scenario_options), cfg)
        self.last_reply: dict[str, dict] = {}
        self._teams = None  # this replay's one TeamRequests over self.host (not the host's lazy own: replay
        # never serves a team request), built at the run's first team record and kept for the run

    def records(self):
        for f in self.files:
            yield from f.records

    def check_continuity(self) -> None:
        rep, files = self.report, self.files
        first = files[0].header
        if first.get("file_index", 0) > 0 or first.get("first_record", 0) > 0:
            rep["notes"].append(f"{files[0].path}: the run's records before record {first.get('first_record')} "
                                f"(files before index {first.get('file_index')}) are not given (rotated away?): "
                                "replay starts from fresh filters there")
        expected = first.get("first_record", 0)
        for f in files:
            if f.header.get("first_record") != expected:
                self._gap(f"{f.path}: starts at record {f.header.get('first_record')}, expected {expected} "
                          "(records or a file in between are missing)")
                expected = f.header.get("first_record")
            for rec in f.records:
                if rec["record"] != expected:
                    self._gap(f"{f.path}: record {rec['record']} follows record {expected - 1} (records missing)")
                expected = rec["record"] + 1
            if f.dropped:
                self._gap(f"{f.path}: the service dropped records it could not write: "
                          + ", ".join(f"{a}: {n}" for a, n in sorted(f.dropped.items())))
            if f.truncated_at is not None:
                rep["notes"].append(f"{f.path}: truncated tail: {f.truncated_bytes} bytes from byte {f.truncated_at} "
                                    "are an incomplete block (the service was killed while writing): ignored")
                if f is not files[-1]:
                    self._gap(f"{f.path}: truncated, but later files of the same run follow")

    def _gap(self, text: str) -> None:
        self.report["gaps"].append(text)

    def replay(self) -> None:
        with _quiet_service_log():
            for rec in self.records():
                self._one(rec)

    def _one(self, rec: dict) -> None:
        rep = self.report
        rep["records"] += 1
        kind, agent = rec["kind"], rec.get("agent")
        rep["kinds"][kind] = rep["kinds"].get(kind, 0) + 1
        rt = self.host.agents.get(agent)
        if kind == F.TEAM:  # its agent field names the members: each is looked up in _team
            self._team(rec)
            return
        if kind == F.RESET:
            if rt is not None:
                rt.reset()
            return
        if rt is None:
            rep["not_recomputed"] += 1  # e.g. a refused request for an agent not served
            return
        x = None if rec.get("x") is None else np.asarray(rec["x"], dtype=np.float64)
        u_des = None if rec.get("u_des") is None else np.asarray(rec["u_des"], dtype=np.float64)
        if kind == F.DECIDE:
            reply = self.host.decide(rt, rec["seq"], x, u_des, rec["dt"]) if self._decidable(rec) else None
            if reply is not None:
                self._compare(rec, reply, COMPARED)
                self.last_reply[agent] = rec
        elif kind == F.RETRY:
            prev = self.last_reply.get(agent)
            if prev is None:
                rep["not_recomputed"] += 1
            else:
                self._compare(rec, prev, COMPARED)
        elif kind in (F.FAIL_SAFE, F.WATCHDOG):
            self._compare(rec, {"u": self.host.fail_safe_u(agent, x).tolist()}, ("u",))
        elif kind == F.REFUSED:
            if rec.get("code") == P.E_INVALID_INPUT and x is not None and u_des is not None:
                try:
                    reply = self.host.decide(rt, rec["seq"], x, u_des, rec["dt"])
                    got = "a decision"
                except P.ProtocolError as exc:
                    got = exc.code
                self._compare(rec, {"code": got}, ("code",))
            else:
                rep["not_recomputed"] += 1

    def _team(self, rec: dict) -> None:
        """A team record: the group's TeamFilter rebuilt (the host's own team code, compiled at the
        run's first team record) and the whole team decision recomputed from the members' filter
        states; each member compared as a single decision (a difference names the member)."""
        team = rec.get(F.TEAM_FIELD)
        if team is None or "error" in team:
            self._diff(rec, "team", team and team.get("error") or "no team column", "not recomputed")
            return
        members, group = team["agents"], tuple(team["group"])
        x = None if rec.get("x") is None else np.asarray(rec["x"], dtype=np.float64)
        if x is None or rec.get("dt") is None or any(m["u_des"] is None for m in members):
            self._diff(rec, "inputs", "x, u_des, dt", "missing in the record")
            return
        from rta_service.service import team_requests as TR

        if self._teams is None:
            self._teams = TR.TeamRequests(self.host)
        teams = self._teams
        got = teams._groups.get(members[0]["agent"])  # (key, the group's agents) here
        if got is None or got[1] != group or any(teams._groups.get(m["agent"]) != got for m in members):
            self._diff(rec, "group", list(group), None if got is None else list(got[1]))
            return
        key = got[0]
        if key not in teams._teams:
            teams.warmup(x, float(rec["dt"]))  # compiled now, as the service did on its thread
        req = TR.TeamRequest(rec["seq"], rec["t"], x, float(rec["dt"]), {m["agent"]: None for m in members})
        part = [TR._Member(m["agent"], self.host.agents[m["agent"]], m["seq"], np.asarray(m["u_des"], dtype=np.float64))
                for m in members]
        if not teams._decide_team(key, part, req):  # the service's own code: the same bits, or it refused
            for m in members:
                self._diff(dict(rec, agent=m["agent"], seq=m["seq"]), "team", "decided by the team program",
                           "the team program refused (or was not built)")
            return
        for m, p in zip(members, part):
            one = dict(rec, agent=m["agent"], seq=m["seq"], **{f: m[f] for f in COMPARED})
            self._compare(one, p.entry, COMPARED)
            self.last_reply[m["agent"]] = one

    def _decidable(self, rec: dict) -> bool:
        ok = rec.get("x") is not None and rec.get("u_des") is not None and rec.get("dt") is not None
        if not ok:
            self._diff(rec, "inputs", "x, u_des, dt", "missing in the record")
        return ok

    def _compare(self, rec: dict, got: dict, fields) -> None:
        self.report["compared"] += 1
        bad = False
        for name in fields:
            if not same(_plain(got.get(name)), rec.get(name)):
                self._diff(rec, name, rec.get(name), _plain(got.get(name)))
                bad = True
        if not bad:
            self.report["identical"] += 1

    def _diff(self, rec: dict, field: str, recorded: Any, recomputed: Any) -> None:
        self.report["differences"].append({"record": rec["record"], "agent": rec.get("agent"), "seq": rec.get("seq"),
                                           "kind": rec["kind"], "op": rec.get("op"), "field": field,
                                           "recorded": recorded, "recomputed": recomputed})


def replay(paths: list[str]) -> tuple[int, dict]:
    """Replay ``paths``; returns (exit status, report)."""
    report: dict = {"files": [], "runs": [], "records": 0, "compared": 0, "identical": 0, "not_recomputed": 0,
                    "kinds": {}, "differences": [], "gaps": [], "notes": [], "errors": []}
    logs: list[F.LogFile] = []
    for path in paths:
        try:
            lf = F.read_log(path)
        except (F.AuditFormatError, OSError) as exc:
            report["errors"].append(str(exc))
            continue
        logs.append(lf)
        report["files"].append({"path": path, "session": lf.header.get("session"), "file_index": lf.header.get("file_index"),
                                "records": len(lf.records), "truncated_at": lf.truncated_at})
    if report["errors"]:
        return EXIT_BAD_LOG, report
    runs: dict[str, list[F.LogFile]] = {}
    for lf in logs:
        runs.setdefault(str(lf.header.get("session")), []).append(lf)
    for session, files in runs.items():
        files.sort(key=lambda f: f.header.get("file_index", 0))
        idx = [f.header.get("file_index") for f in files]
        if len(set(idx)) != len(idx):
            report["errors"].append(f"run {session}: two files with the same file_index {idx}")
            return EXIT_BAD_LOG, report
        try:
            run = Run(files, report)
        except Exception as exc:  # noqa: BLE001 - any failure to rebuild the filters is a bad log for this replay
            report["errors"].append(f"run {session}: cannot rebuild the filters from the header: {type(exc).__name__}: {exc}")
            return EXIT_BAD_LOG, report
        h = files[0].header
        report["runs"].append({"session": session, "service": h.get("service"), "scenario": h.get("scenario"),
                               "filter_kind": h.get("filter_kind"), "version": h.get("version"),
                               "files": [f.path for f in files]})
        run.check_continuity()
        run.replay()
    status = EXIT_DIFFERENT if report["differences"] or report["gaps"] else EXIT_IDENTICAL
    return status, report


def format_report(status: int, report: dict) -> str:
    lines = []
    for e in report["errors"]:
        lines.append(f"bad log: {e}")
    for n in report["notes"]:
        lines.append(f"note: {n}")
    for g in report["gaps"]:
        lines.append(f"gap: {g}")
    for d in report["differences"]:
        lines.append(f"DIFFERS record {d['record']} ({d['agent']} seq {d['seq']}, {d['kind']} {d['op']}): "
                     f"{d['field']}: recorded {d['recorded']!r}, recomputed {d['recomputed']!r}")
    kinds = ", ".join(f"{k} {n}" for k, n in sorted(report["kinds"].items()))
    verdict = {EXIT_IDENTICAL: "all identical", EXIT_DIFFERENT: "DIFFERENT", EXIT_BAD_LOG: "BAD LOG"}[status]
    lines.append(f"replay: {len(report['files'])} file(s), {len(report['runs'])} run(s), {report['records']} records "
                 f"({kinds}); {report['compared']} recomputed, {report['identical']} identical, "
                 f"{len(report['differences'])} difference(s), {report['not_recomputed']} not recomputed: {verdict}")
    return "\n".join(lines)


def main(options: ReplayOptions) -> int:
    status, report = replay(list(options.logs))
    if options.json:
        report["exit"] = status
        sys.stdout.write(P.dumps_strict(_plain(report)).decode() + "\n")
    else:
        print(format_report(status, report))
    return status

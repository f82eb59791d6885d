"""Team records in the audit log (docs/audit.md, "Team records"; issue 17): one record per call of a
group's vmapped team program, and ``rta-service replay`` rebuilding the group's TeamFilter.

One real ``rta-service serve --filter`` process (three carts sharing one compiled filter with their
own walls: one team group, a small program that compiles in seconds) on a free loopback port, team
requests over Zenoh until the team program decides them, SIGTERM; its log replayed as it is, with one
agent's output edited, with a team record cut short, with the file cut inside a team record, and as
a format-2 log (the version before team records).
"""

from __future__ import annotations

import signal
import struct
import sys
import textwrap
import time

import numpy as np
import pytest

from rta_service.service import audit_format as F
from rta_service.service import protocol as P
from rta_service.service import replay as R
from rta_service.service.client import RTAClient
from service_procs import READY_TIMEOUT, Proc, ep, free_port, with_path

FACTORY = textwrap.dedent('''
    import jax.numpy as jnp
    import rta_service as rta

    def cart(wall_at=10.0):
        system = rta.ControlAffineSystem(f=lambda x, p: jnp.array([x[1], 0.0]),
                                         g=lambda x, p: jnp.array([[0.0], [1.0]]), u_min=-1.0, u_max=1.0)
        wall = rta.Constraint("wall", lambda x, p: jnp.sqrt(2 * 0.8 * jnp.maximum(p["w"] - 0.05 - x[0], 0.0)) - x[1],
                              phi=lambda x, p: p["w"] - x[0], alpha=(1.0, 0.0))
        brake = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]))
        return rta.ExplicitASIF(system, [wall], backup=brake, params={"w": jnp.float64(wall_at)})

    def carts():  # one filter, three agents with their own walls: one team group
        f = cart()
        return {"c1": f, "c2": (f, {"w": jnp.float64(9.5)}), "c3": (f, {"w": jnp.float64(12.0)})}
''')
AGENTS = ["c1", "c2", "c3"]
DT = 0.05


@pytest.fixture(scope="module")
def team_log(tmp_path_factory):
    """Team requests (the request naming the agents out of the group's order, one naming two of
    them, one with an unknown agent), a single request between them, an exact retry; then SIGTERM."""
    d = tmp_path_factory.mktemp("team-audit")
    (d / "rta_r_carts.py").write_text(FACTORY)
    sys.path.insert(0, str(d))  # replay imports the factory, as the service did
    path = str(d / "audit.log")
    port = free_port()
    proc = Proc(["serve", "--filter", "rta_r_carts:carts", "--listen", ep(port), "--service-name", "tm",
                 "--audit-log", path], d, env=with_path(d))
    replies = []
    try:
        proc.wait_line("READY")
        with RTAClient(connect=[ep(port)], service="tm", timeout=10.0) as c:
            c.wait_ready(READY_TIMEOUT)
            seq, deadline = 0, time.monotonic() + 60
            while True:  # the team program compiles on a thread at the first team request: alone until then
                r = c.filter_team({a: [0.2] for a in AGENTS}, [1.0, 0.1], DT, t=seq * DT, seq=seq)
                seq += 1
                if r.vmapped == 3 or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert r.vmapped == 3, "the team program was not ready within 60 s"
            rng = np.random.default_rng(7)
            for k in range(6):
                x = [8.0 + rng.uniform(0.0, 1.5), rng.uniform(0.0, 1.2)]
                order = AGENTS[::-1] if k % 2 else [AGENTS[1], AGENTS[0], AGENTS[2]]
                replies.append((seq, order, c.filter_team({a: [rng.uniform(-1.5, 1.5)] for a in order}, x, DT,
                                                          t=seq * DT, seq=seq)))
                seq += 1
            replies.append((seq, ["c3", "c1"], c.filter_team({"c3": [1.0], "c1": [0.9]}, [9.0, 1.0], DT, t=seq * DT,
                                                            seq=seq)))
            seq += 1
            single = c.filter("c2", [9.0, 1.0], [1.0], DT, t=seq * DT, seq=seq)
            seq += 1
            with RTAClient(session=c.session, service="tm", timeout=10.0) as m:  # msgpack, with an unknown agent
                mixed = m.filter_team({"c1": [1.0], "nobody": [0.0], "c2": [0.5]}, [9.2, 0.9], DT, t=seq * DT, seq=seq)
            seq += 1
            body = P.dumps({"v": 1, "seq": seq, "t": seq * DT, "dt": DT, "x": [9.0, 0.8],
                            "agents": {a: {"u_des": [1.0]} for a in AGENTS}})
            first, again = c.filter_team_raw(body, AGENTS), c.filter_team_raw(body, AGENTS)  # an exact retry
    finally:
        rc = proc.stop(signal.SIGTERM)
    return {"path": path, "rc": rc, "replies": replies, "single": single, "mixed": mixed, "retry": (first, again),
            "stderr": proc.stderr()}


def frames(path: str) -> list[dict]:
    with open(path, "rb") as fh:
        got, cut = F.read_frames(fh.read(), path)
    assert cut is None
    return got


def write_frames(path: str, payloads: list[dict]) -> None:
    with open(path, "wb") as fh:
        fh.write(b"".join(F.frame(p) for p in payloads))


def team_entries(payloads: list[dict]) -> list[tuple[int, int, dict]]:
    """(frame index, row, the raw team entry) of every team record, in file order."""
    return [(i, j, e) for i, p in enumerate(payloads) if p["kind"] == "block"
            for j, e in enumerate(p["columns"]["team"]) if e is not None]


def f64(b: bytes) -> list[float]:
    return list(struct.unpack(f"<{len(b) // 8}d", b))


def test_a_served_team_request_replays_with_no_difference(team_log):
    assert team_log["rc"] == 0, team_log["stderr"]
    status, report = R.replay([team_log["path"]])
    assert status == R.EXIT_IDENTICAL, R.format_report(status, report)
    assert report["differences"] == [] and report["gaps"] == [] and report["kinds"][F.TEAM] >= 8
    recs = F.read_log(team_log["path"]).records
    teams = [r for r in recs if r["kind"] == F.TEAM]
    # the 7 team program calls before the last two (the mixed one, the raw request; its exact retry decided
    # nothing): the six steps and the pair, one a reply in team_log["replies"]
    for (seq, order, reply), rec in zip(team_log["replies"], teams[-9:-2]):
        assert rec["seq"] == seq and [m["agent"] for m in rec["team"]["agents"]] == order  # the request's order
        assert rec["team"]["group"] == AGENTS and rec["agent"] == ",".join(order)
        for m in rec["team"]["agents"]:  # what the client was answered, bit for bit
            got = reply.replies[m["agent"]]
            assert np.asarray(m["u"]).tobytes() == np.asarray(got.u).tobytes()
            assert m["status"] == got.status and m["active"] == list(got.active) and m["u_des"] is not None
    mixed = teams[-2]
    assert [m["agent"] for m in mixed["team"]["agents"]] == ["c1", "c2"]
    assert any(r["kind"] == F.REFUSED and r["agent"] == "nobody" for r in recs)
    decided = [r["kind"] for r in recs if r["kind"] != F.RESET]  # (a replica resets its agents as it starts and stops leading)
    assert decided[-4:] == [F.TEAM, F.RETRY, F.RETRY, F.RETRY]  # the retry: each member's cached reply
    assert report["compared"] >= sum(len(r["team"]["agents"]) for r in teams) + 3
    assert any(m["intervening"] for r in teams for m in r["team"]["agents"])  # the walls bind somewhere
    assert any(r["kind"] == F.DECIDE and r["op"] == "filter" and r["agent"] == "c2" for r in recs)  # the single one


def test_an_edited_agent_output_is_reported_for_that_agent_only(team_log, tmp_path):
    payloads = frames(team_log["path"])
    i, j, entry = team_entries(payloads)[-4]  # the sixth step: three members (then the pair, the mixed one, the retried one)
    lens, data = entry["u"]
    u = f64(data)
    assert lens == [1, 1, 1]
    u[1] = float(np.nextafter(u[1], np.inf))  # the second member's command, one bit off
    entry["u"] = [lens, struct.pack(f"<{len(u)}d", *u)]
    bad = str(tmp_path / "edited.log")
    write_frames(bad, payloads)
    status, report = R.replay([bad])
    assert status == R.EXIT_DIFFERENT
    (d,) = report["differences"]
    assert d["agent"] == entry["agents"][1] and d["field"] == "u" and d["kind"] == F.TEAM
    assert d["recorded"] == [u[1]] and d["recomputed"] == [float(np.nextafter(u[1], -np.inf))]
    assert payloads[i]["columns"]["record"][j] == d["record"]
    assert f"DIFFERS record {d['record']} ({d['agent']} seq" in R.format_report(status, report)


@pytest.mark.parametrize("name, cut", [
    ("u_des cut short", lambda e: e.update(u_des=[e["u_des"][0], e["u_des"][1][:-8]])),
    ("a member's fields missing", lambda e: e.update(status=e["status"][:-1])),
    ("not a map", lambda e: e.clear()),
])
def test_a_truncated_team_record_is_reported_not_crashed_on(team_log, tmp_path, name, cut):
    payloads = frames(team_log["path"])
    i, j, entry = team_entries(payloads)[-4]
    cut(entry)
    bad = str(tmp_path / "cut.log")
    write_frames(bad, payloads)
    status, report = R.replay([bad])
    assert status == R.EXIT_DIFFERENT, R.format_report(status, report)
    ours = [d for d in report["differences"] if d["record"] == payloads[i]["columns"]["record"][j]]
    assert [d["field"] for d in ours] == ["team"] and "not whole" in ours[0]["recorded"]
    assert report["errors"] == []


def test_a_file_cut_inside_a_team_record_is_a_truncated_tail(team_log, tmp_path):
    """A SIGKILL during the write of a block holding team records: the complete frames replay, the
    cut one is reported as the truncated tail."""
    data = open(team_log["path"], "rb").read()
    payloads = frames(team_log["path"])
    last_team_frame = max(i for i, _, _ in team_entries(payloads))
    end = sum(len(F.frame(p)) for p in payloads[:last_team_frame + 1])
    bad = str(tmp_path / "killed.log")
    open(bad, "wb").write(data[:end - 40])
    status, report = R.replay([bad])
    assert status == R.EXIT_IDENTICAL, R.format_report(status, report)
    assert any("truncated tail" in n for n in report["notes"])
    assert report["records"] == sum(p["n"] for p in payloads[1:last_team_frame])


def test_a_format_2_log_still_replays(team_log, tmp_path):
    """The version before team records (no team column): its records replay as they did."""
    lf = F.read_log(team_log["path"])
    first_team = next(k for k, r in enumerate(lf.records) if r["kind"] == F.TEAM)
    assert first_team > 0  # the decisions made alone while the team program compiled
    old = dict(lf.header, format=2)
    blk = F.block(lf.records[:first_team], instance=lf.records[0]["instance"])
    del blk["columns"][F.TEAM_FIELD]
    path = str(tmp_path / "v2.log")
    write_frames(path, [old, blk])
    status, report = R.replay([path])
    assert status == R.EXIT_IDENTICAL, R.format_report(status, report)
    assert report["records"] == first_team and report["compared"] >= 1
    bad = dict(old, format=4)
    write_frames(path, [bad, blk])
    assert R.replay([path])[0] == R.EXIT_BAD_LOG

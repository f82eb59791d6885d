"""The client matches a reply to its request by seq (docs/protocol.md, "Python"): a reply, or a team
reply's entry, that echoes another seq raises ProtocolError (``seq_regression``) and its command is
never returned. A scripted replier (a real Zenoh session on a free 127.0.0.1 port) answers with
whatever seq the test sets; a retry resends the same request, so it still matches."""

from __future__ import annotations

import json
import threading

import pytest
import zenoh

from rta_service.service import protocol as P
from rta_service.service.client import RTAClient
from rta_service.service.keyexpr import ServiceKeys
from service_procs import ep, free_port

SAFE_U = [0.25, -0.5]


def _reply(seq: int) -> dict:
    return {"v": P.PROTOCOL_VERSION, "seq": seq, "u": list(SAFE_U), "intervening": False, "active": [],
            "values": {}, "status": "ok", "fallback": None, "latency_us": 5.0}


class ScriptedReplier:
    """Answers filter and team queries; ``shift`` is added to the seq it echoes (0: the right one),
    ``shift_agent`` to that one team entry's only; ``drop_first`` queries go unanswered (a timeout)."""

    def __init__(self, port: int):
        keys = ServiceKeys("rta")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([ep(port)]))
        self.session = zenoh.open(conf)
        self.shift, self.shift_agent, self.drop_first = 0, None, 0
        self.seen: list[dict] = []
        self._lock = threading.Lock()
        self._entities = [self.session.declare_queryable(f"{keys.prefix}/*/filter", self._on_query),
                          self.session.liveliness().declare_token(keys.alive)]

    def _on_query(self, query):
        msg = P.loads(query.payload.to_bytes(), P.JSON)
        with self._lock:
            self.seen.append(msg)
            if len(self.seen) <= self.drop_first:
                return  # unanswered: the client's get times out
        if "agents" in msg:  # a team request: one entry per agent, each with the seq sent for it
            seqs = {a: e.get("seq", msg["seq"]) for a, e in msg["agents"].items()}
            agents = {a: _reply(s + (self.shift if a == self.shift_agent else 0)) for a, s in seqs.items()}
            body = {"v": P.PROTOCOL_VERSION, "seq": msg["seq"] + (0 if self.shift_agent else self.shift),
                    "vmapped": len(agents), "latency_us": 5.0, "agents": agents}
        else:
            body = _reply(msg["seq"] + self.shift)
        query.reply(query.key_expr, json.dumps(body), encoding=zenoh.Encoding(P.JSON))

    def close(self):
        for e in self._entities:
            e.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def link():
    port = free_port()
    replier = ScriptedReplier(port)
    client = RTAClient(ep(port), timeout=0.5, retries=1)
    client.wait_ready(10.0)
    yield replier, client
    client.close()
    replier.close()


@pytest.fixture
def replier(link):
    r, _ = link
    r.shift, r.shift_agent, r.drop_first = 0, None, 0
    r.seen.clear()
    return r


def test_a_filter_reply_with_the_request_seq_is_returned(link, replier):
    _, client = link
    got = client.filter("a1", [0.0] * 4, [1.0, 1.0], 0.1, seq=7)
    assert got.seq == 7 and list(got.u) == SAFE_U


@pytest.mark.parametrize("shift", [-1, 1])
def test_a_filter_reply_with_another_seq_raises(link, replier, shift):
    _, client = link
    replier.shift = shift
    with pytest.raises(P.ProtocolError) as exc:
        client.filter("a1", [0.0] * 4, [1.0, 1.0], 0.1, seq=20)
    assert exc.value.code == P.E_SEQ and f"seq {20 + shift}" in str(exc.value) and "seq 20" in str(exc.value)


def test_a_team_reply_with_another_seq_raises(link, replier):
    _, client = link
    replier.shift = 3
    with pytest.raises(P.ProtocolError) as exc:
        client.filter_team({"a1": [1.0, 1.0], "a2": [0.0, 0.0]}, [0.0] * 4, 0.1, seq=30)
    assert exc.value.code == P.E_SEQ and "team request" in str(exc.value)


def test_a_team_entry_with_another_seq_than_sent_for_its_agent_raises(link, replier):
    _, client = link
    ok = client.filter_team({"a1": [1.0, 1.0], "a2": [0.0, 0.0]}, [0.0] * 4, 0.1, seq=40, seqs={"a2": 44})
    assert ok.replies["a1"].seq == 40 and ok.replies["a2"].seq == 44
    replier.shift_agent, replier.shift = "a2", 1
    with pytest.raises(P.ProtocolError) as exc:
        client.filter_team({"a1": [1.0, 1.0], "a2": [0.0, 0.0]}, [0.0] * 4, 0.1, seq=50, seqs={"a2": 54})
    assert exc.value.code == P.E_SEQ and "'a2'" in str(exc.value) and "seq 55" in str(exc.value)


def test_a_retry_resends_the_same_seq_and_its_reply_matches(link, replier):
    _, client = link
    replier.drop_first = 1  # the first attempt times out; the retry (retries=1) is answered
    got = client.filter("a1", [0.0] * 4, [1.0, 1.0], 0.1, seq=60)
    assert got.seq == 60 and [m["seq"] for m in replier.seen] == [60, 60]
    replier.seen.clear()
    team = client.filter_team({"a1": [1.0, 1.0]}, [0.0] * 4, 0.1, seq=70)
    assert team.seq == 70 and team.replies["a1"].seq == 70 and [m["seq"] for m in replier.seen] == [70, 70]

"""The bridge's decider (rta_mavlink.decider) against a scripted service on real Zenoh (loopback TCP, a free port).

The scripted service speaks the protocol (liveliness token, status, agent reset, the desired → safe stream)
and answers each desired command with what the test scripts: a real service never sends a decision out of
bounds or for another seq, so these are the replies only a scripted one can send. Fast: no JAX, no filter.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from rta_mavlink.decider import NoDecision, ServiceDecider
from rta_service.service import protocol as P
from rta_service.service.keyexpr import ServiceKeys

AGENT = "uav1"
LOWER, UPPER = [-4.0, -4.0, -6.0], [4.0, 4.0, 6.0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _reply(seq: int, u) -> bytes:
    return P.dumps({"v": P.PROTOCOL_VERSION, "seq": seq, "u": list(u), "intervening": False, "active": [],
                    "values": {}, "status": "ok", "fallback": None, "latency_us": 10.0}, P.JSON)


class ScriptedService:
    """``answer(seq, u_des)`` → the list of ``safe`` bodies to publish for that desired command."""

    def __init__(self, port: int):
        self.keys = ServiceKeys("rta")
        self.port = port
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.session = zenoh.open(conf)
        self.answer = lambda seq, u_des: [_reply(seq, u_des)]
        self.desired: list[dict] = []
        self.encodings: list[str] = []
        self.states: list[dict] = []
        self._safe = self.session.declare_publisher(self.keys.safe(AGENT), encoding=zenoh.Encoding(P.JSON))
        self._entities = [
            self.session.declare_queryable(self.keys.status, self._on_status),
            self.session.declare_queryable(self.keys.agent_reset(AGENT), self._on_reset),
            self.session.declare_subscriber(self.keys.desired(AGENT), self._on_desired),
            self.session.declare_subscriber(self.keys.state(AGENT), lambda s: self.states.append(json.loads(s.payload.to_bytes()))),
            self.session.liveliness().declare_token(self.keys.alive),
        ]

    def _on_status(self, query):
        status = {"v": P.PROTOCOL_VERSION, "service": "rta", "scenario": "multirotor", "agents": [AGENT], "control_dim": 3,
                  "layout": {"parts": {AGENT: list(range(6))},
                             "agents": {AGENT: {"control_lower": LOWER, "control_upper": UPPER}}}}
        query.reply(query.key_expr, json.dumps(status), encoding=zenoh.Encoding(P.JSON))

    def _on_reset(self, query):
        query.reply(query.key_expr, json.dumps({"v": P.PROTOCOL_VERSION, "reset": [AGENT]}), encoding=zenoh.Encoding(P.JSON))

    def _on_desired(self, sample):
        msg = P.loads(sample.payload.to_bytes(), P.JSON)
        self.desired.append(msg)
        self.encodings.append(str(sample.encoding))
        for body in self.answer(msg["seq"], msg["u_des"]):
            self._safe.put(body)

    def close(self):
        for e in self._entities:
            e.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def rig():
    port = _free_port()
    svc = ScriptedService(port)
    dec = ServiceDecider(AGENT, [f"tcp/127.0.0.1:{port}"], ready_timeout=10.0)
    yield svc, dec
    dec.close()
    svc.close()


def test_a_passed_decision_comes_back_and_the_messages_are_json(rig):
    svc, dec = rig
    svc.answer = lambda seq, u_des: [_reply(seq, u_des)]
    reply = dec.decide(np.array([1.0, -0.5, 0.25]), 0.02, 2.0)
    assert reply.u.tolist() == [1.0, -0.5, 0.25]
    assert svc.desired[-1]["u_des"] == [1.0, -0.5, 0.25] and svc.desired[-1]["seq"] == reply.seq
    assert svc.encodings[-1] == P.JSON  # the publisher's encoding, though put() no longer names it
    dec.publish_state(np.array([1.0, 2.0, -3.0, 0.0, 0.5, 0.0]))
    end = time.monotonic() + 2
    while not svc.states and time.monotonic() < end:
        time.sleep(0.01)
    assert svc.states and svc.states[-1]["x"] == [1.0, 2.0, -3.0, 0.0, 0.5, 0.0]
    assert len(dec.round_trip_us) >= 1 and dec.round_trip_us[-1] > 0


def test_a_reply_for_another_seq_is_never_this_decision(rig):
    """An older seq's reply (late, or replayed) arrives first: it is skipped, the awaited one is taken."""
    svc, dec = rig
    svc.answer = lambda seq, u_des: [_reply(seq - 1, [3.0, 3.0, 3.0]), _reply(seq + 1, [3.0, 3.0, 3.0]),
                                     _reply(seq, u_des)]
    reply = dec.decide(np.array([0.5, 0.0, 0.0]), 0.02, 2.0)
    assert reply.u.tolist() == [0.5, 0.0, 0.0] and reply.seq == svc.desired[-1]["seq"]


def test_only_other_seqs_is_service_silent_within_the_wait(rig):
    svc, dec = rig
    svc.answer = lambda seq, u_des: [_reply(seq - 1, u_des), _reply(seq + 5, u_des)]
    t = time.monotonic()
    with pytest.raises(NoDecision) as exc:
        dec.decide(np.array([0.5, 0.0, 0.0]), 0.02, 0.2)
    assert exc.value.reason == "service_silent"
    assert 0.19 <= time.monotonic() - t < 1.0


def test_a_late_reply_is_not_taken_by_the_next_decision(rig):
    """seq N's reply comes after decide(N) gave up (and is queued): decide(N + 1) must not return it."""
    svc, dec = rig
    late = []
    svc.answer = lambda seq, u_des: late.append(_reply(seq, [3.5, 3.5, 3.5])) or []
    with pytest.raises(NoDecision):
        dec.decide(np.array([0.1, 0.0, 0.0]), 0.02, 0.1)
    svc.answer = lambda seq, u_des: [late[0], _reply(seq, u_des)]
    reply = dec.decide(np.array([0.2, 0.0, 0.0]), 0.02, 2.0)
    assert reply.u.tolist() == [0.2, 0.0, 0.0]


@pytest.mark.parametrize("u", [[4.5, 0.0, 0.0], [0.0, 0.0, -6.1], [1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
def test_a_decision_outside_the_bounds_or_of_the_wrong_size_is_bad_reply(rig, u):
    svc, dec = rig
    svc.answer = lambda seq, u_des: [_reply(seq, u)]
    with pytest.raises(NoDecision) as exc:
        dec.decide(np.array([0.5, 0.0, 0.0]), 0.02, 2.0)
    assert exc.value.reason == "bad_reply"


def test_a_non_finite_decision_is_never_returned(rig):
    """The protocol's NaN literal in ``u``: the reply parser refuses it, so no decision (service_silent)."""
    svc, dec = rig
    svc.answer = lambda seq, u_des: [_reply(seq, [float("nan"), 0.0, 0.0])]
    with pytest.raises(NoDecision) as exc:
        dec.decide(np.array([0.5, 0.0, 0.0]), 0.02, 0.2)
    assert exc.value.reason == "service_silent"


def test_a_non_finite_desired_goes_out_as_the_protocols_nan_literal(rig):
    """Never written as ``null`` (orjson's way): the service must see the NaN to refuse it by name."""
    svc, dec = rig
    svc.answer = lambda seq, u_des: []
    with pytest.raises(NoDecision):
        dec.decide(np.array([math.nan, 0.0, 0.0]), 0.02, 0.1)
    got = svc.desired[-1]["u_des"][0]
    assert isinstance(got, float) and math.isnan(got)


def test_the_spin_wait_still_meets_the_deadline_and_takes_the_reply(rig):
    svc, _ = rig
    dec = ServiceDecider(AGENT, [f"tcp/127.0.0.1:{svc.port}"], ready_timeout=10.0, spin_s=0.002)
    try:
        svc.answer = lambda seq, u_des: [_reply(seq, u_des)]
        assert dec.decide(np.array([0.3, 0.0, 0.0]), 0.02, 2.0).u.tolist() == [0.3, 0.0, 0.0]
        svc.answer = lambda seq, u_des: []
        t = time.monotonic()
        with pytest.raises(NoDecision):
            dec.decide(np.array([0.3, 0.0, 0.0]), 0.02, 0.001)  # a wait shorter than the spin: the wait wins
        assert time.monotonic() - t < 0.05
    finally:
        dec.close()
    with pytest.raises(ValueError, match="spin_s"):
        ServiceDecider(AGENT, [], spin_s=float("nan"))

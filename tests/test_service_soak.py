"""The soak bench's own machinery (``bench/service_soak.py``): its lean sender must send exactly the
protocol's requests and check every reply, or a soak could report a pass it did not measure.

* :class:`RequestTemplate`: the patched msgpack / formatted JSON bodies decode to the request
  ``protocol.filter_request`` builds, and the service's parser accepts them (large seq, negative t).
* :class:`ReplyCheck`: each way a reply can be wrong (its key, its seq: not sent or answered twice,
  its status, its command: out of bounds, non-finite, the wrong length, not numbers, undecodable)
  is counted ``bad`` and never ``answered``; a typed error is ``refused`` by code, Zenoh's
  ``Timeout`` neither.
* Two bounded runs against a real ``rta-service serve`` (a few seconds each): JSON requests all
  answered and checked (the msgpack default runs in test_service_faults' short soak), and the
  demo filter's fault trigger, whose fail-safe replies must every one be counted bad (the run
  overloaded), not answered.

The 50 agents x 100 Hz x 60 s profile is a bench command (docs/operations.md, "Limits and soak").
"""

from __future__ import annotations

import importlib.util
import math
import pathlib

import msgpack
import numpy as np
import orjson
import pytest

from rta_service.service import protocol as P
from rta_service.service.demo import FAULT_TRIGGER, make_scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]
SC = make_scenario(3)
X0 = SC.initial_state()


def _soak_module():
    spec = importlib.util.spec_from_file_location("service_soak_machinery", ROOT / "bench" / "service_soak.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


soak = _soak_module()


@pytest.mark.parametrize("encoding, codec", [("msgpack", P.MSGPACK), ("json", P.JSON)])
def test_the_template_bodies_are_the_protocol_request(encoding, codec):
    tmpl = soak.RequestTemplate(X0, (0.5, -0.25), SC.dt, encoding)
    for seq, t in ((0, 0.0), (1, 0.01), (12345, -3.5), (P.SEQ_MAX, 1e9), (7, 0.1 + 0.2)):
        body = tmpl.body(seq, t)
        assert P.loads(body, codec) == P.filter_request(seq, t, X0, (0.5, -0.25), SC.dt)
        req = P.decode_filter_request(body, codec, SC.state_dim, SC.control_dim)
        assert (req.seq, req.t, req.dt) == (seq, t, SC.dt) and type(req.seq) is int
        np.testing.assert_array_equal(req.x, X0)
    tmpl.check(3, 0.03)  # its own self-check passes
    tmpl.fields["dt"] = 0.5  # a template that no longer sends what it says: the self-check refuses it
    with pytest.raises(SystemExit, match="request template is wrong"):
        tmpl.check(3, 0.03)


class _Payload:
    def __init__(self, body: bytes):
        self._body = body

    def to_bytes(self) -> bytes:
        return self._body


class _Sample:
    def __init__(self, key: str, body: bytes):
        self.key_expr, self.payload = key, _Payload(body)


class _Reply:
    """What ReplyCheck reads of a zenoh.Reply: ``ok`` (a sample) or ``err`` (its payload)."""

    def __init__(self, key: str | None = None, body: bytes = b"", err: bytes | None = None):
        self.ok = None if err is not None else _Sample(key, body)
        self.err = None if err is None else _Sample("", err)


KEYS = ["rta/soak/agent1/filter", "rta/soak/agent2/filter"]
BOUNDS = [([-1.0, -1.0], [1.0, 1.0])] * 2


def _reply(seq: int, u=(0.5, 0.1), status="ok", intervening=False, v=1) -> bytes:
    return msgpack.packb({"v": v, "seq": seq, "u": list(u), "intervening": intervening, "active": [], "values": {},
                          "status": status, "fallback": None, "latency_us": 10.0}, use_bin_type=True)


def test_every_wrong_reply_is_counted_bad_and_never_answered():
    check = soak.ReplyCheck(6, KEYS, 10, "msgpack", BOUNDS)  # seq0 10: request j = (seq - 10) * 2 + agent
    check.n_sent = 4  # requests 0..3 (seq 10 and 11 of both agents) are out
    check.on_reply(_Reply(KEYS[0], _reply(10)))  # request 0: good
    check.on_reply(_Reply(KEYS[1], _reply(11, u=(-1.0, 1.0))))  # request 3: good, on the bounds
    assert check.ok == 2 and not check.bad
    bad = [
        ("seq", _Reply(KEYS[0], _reply(10))),  # request 0 answered twice
        ("seq", _Reply(KEYS[0], _reply(12))),  # request 4: not sent yet
        ("seq", _Reply(KEYS[0], _reply(9))),  # before the phase
        ("seq", _Reply(KEYS[0], _reply(10.0))),  # seq not an integer
        ("key", _Reply("rta/soak/agent9/filter", _reply(10))),
        ("status", _Reply(KEYS[1], _reply(10, status="fail_safe"))),
        ("status", _Reply(KEYS[1], _reply(10, intervening=1))),
        ("u", _Reply(KEYS[1], _reply(10, u=(1.5, 0.0)))),  # out of the bounds
        ("u", _Reply(KEYS[1], _reply(10, u=(math.nan, 0.0)))),  # msgpack carries NaN
        ("u", _Reply(KEYS[1], _reply(10, u=(0.0, math.inf)))),
        ("u", _Reply(KEYS[1], _reply(10, u=(0.0,)))),  # the wrong length
        ("u", _Reply(KEYS[1], _reply(10, u=("0.1", 0.0)))),
        ("u", _Reply(KEYS[1], _reply(10, u=(0, 0)))),  # integers are not the float64 a reply carries
        ("not_v1", _Reply(KEYS[1], _reply(10, v=2))),
        ("decode", _Reply(KEYS[1], b"\xc1 not msgpack")),
    ]
    for why, reply in bad:
        check.on_reply(reply)
    want: dict[str, int] = {}
    for why, _ in bad:
        want[why] = want.get(why, 0) + 1
    assert check.bad == want and check.ok == 2
    answered = ~np.isnan(check.answered)
    assert answered.tolist() == [True, False, False, True, False, False]  # none of the bad ones answered a request
    check.on_reply(_Reply(err=P.error_payload(P.E_SEQ, "seq 3 is not after 4", P.MSGPACK)))
    check.on_reply(_Reply(err=b"Timeout"))  # Zenoh's own error reply
    assert check.refused == {P.E_SEQ: 1} and check.zenoh_errors == 1
    assert check.outcomes() == 2 + len(bad) + 2


def test_json_replies_are_checked_the_same_way():
    check = soak.ReplyCheck(2, KEYS[:1], 1, "json", BOUNDS[:1])
    check.n_sent = 2
    good = {"v": 1, "seq": 1, "u": [0.5, 0.1], "intervening": False, "status": "ok"}
    check.on_reply(_Reply(KEYS[0], orjson.dumps(good)))
    check.on_reply(_Reply(KEYS[0], b'{"v": 1, "seq": 2, "u": [NaN, 0.1], "intervening": false, "status": "ok"}'))
    check.on_reply(_Reply(KEYS[0], orjson.dumps(dict(good, seq=2, u=[0.5, -1.01]))))
    assert check.ok == 1 and check.bad == {"decode": 1, "u": 1}  # orjson refuses NaN: undecodable, never answered


def _run(*argv: str) -> dict:
    return soak.run(soak.parse_args(["--agents", "3", "--rss-period", "0.5", *argv]))


def test_a_short_json_soak_answers_and_checks_every_request():
    report = _run("--rate", "50", "--seconds", "2", "--encoding", "json")
    assert report["encoding"] == "json" and report["service_alive_at_end"]
    assert report["sent"] == report["planned"] == 300 and report["unsent"] == 0, report
    assert report["answered"] == 300 and report["bad"] == 0 and report["refused"] == 0 and report["unanswered"] == 0, report
    assert report["round_trip_ms"]["p50"] > 0 and report["service_cpu_us_per_request"]["total"] > 0
    assert report["client_cpu_us_per_request"] > 0 and report["machine"]["loadavg"][0] >= 0


def test_a_soak_whose_replies_are_fail_safes_counts_every_one_bad():
    """The demo filter raises on its fault trigger: the service answers with its internal_error
    fail-safe (status "fail_safe"). Such a reply is an answer the bench must not count as passed."""
    report = _run("--rate", "50", "--seconds", "1", "--u-des", f"{FAULT_TRIGGER},0")
    assert report["sent"] == 150 and report["answered"] == 0 and report["bad"] == 150, report
    assert report["bad_reasons"] == {"status": 150} and report["unanswered"] == 0 and report["overloaded"] is True


# ---------------------------------------------------------------- the latency window (what a soak's RSS slope was)
def test_the_latency_window_holds_the_last_values_and_allocates_nothing_per_request():
    """Defect: each agent's latency window was a deque of Python floats, which grew the service by
    ~0.25 MB per agent until it held 8192 (82 s at 100 Hz): most of a soak's RSS slope. Now a ring
    allocated with the agent: appending keeps nothing."""
    import tracemalloc

    from rta_service.service.agent import LATENCY_WINDOW, AgentRuntime

    rt = AgentRuntime("agent1", rta=None, deadline=0.5)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(LATENCY_WINDOW + 100):
            rt.latencies.append(float(i) * 1.5)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 1024, grown  # the deque kept 8192 floats: about 260 kB
    held = np.sort(rt.latencies.values())
    np.testing.assert_array_equal(held, np.arange(100, LATENCY_WINDOW + 100) * 1.5)  # the last ones, the first overwritten
    lat = rt.counters()["latency_us"]
    assert lat["n"] == LATENCY_WINDOW and lat["max"] == (LATENCY_WINDOW + 99) * 1.5
    assert lat["p50"] == pytest.approx(float(np.percentile(held, 50)))
    rt.clear_counters()
    assert rt.counters()["latency_us"] == {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}
    rt.latencies.append(7.0)
    assert rt.latencies.values().tolist() == [7.0] and len(rt.latencies) == 1

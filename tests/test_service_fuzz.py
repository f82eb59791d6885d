"""Issue 15, "Reliability campaign: fuzz": a seeded corpus of malformed messages sent to ONE running
``rta-service serve`` process (real Zenoh on a free loopback port) on the filter, reset, state and
desired keys, with valid traffic interleaved.

Promises tried (docs/protocol.md):

* no crash: the process is alive, logged no traceback and answers status at the end;
* every malformed query gets exactly one error reply whose code is in the doc's "Errors" table (the
  code the malformation decides, where it decides one), never a command; every malformed stream
  message is refused (a documented code on ``.../error``, counted) and publishes no ``safe`` command;
  a wildcard query gets the status reply or nothing, a wildcard put is dropped;
* the valid traffic's answers (filter replies, ``safe`` messages, counters) are those a fresh
  service gives the same valid traffic without the fuzz: nothing malformed moved any bookkeeping.

The CI profile sends ``FUZZ_N`` = 12,000 malformed messages (about 10 s here); ``RTA_LONG=1`` sends
100,000 (``RTA_FUZZ_N`` sets any other figure, ``RTA_FUZZ_SEED`` the seed).
"""

from __future__ import annotations

import collections
import json
import math
import os
import pathlib
import random
import re
import threading
import time
from dataclasses import dataclass

import msgpack
import pytest
import zenoh

from rta_service.service import protocol as P
from rta_service.service.client import RTAClient
from rta_service.service.demo import make_scenario
from service_procs import READY_TIMEOUT, ep, free_port, serve

FUZZ_N = int(os.environ.get("RTA_FUZZ_N", 100_000 if os.environ.get("RTA_LONG") == "1" else 12_000))
SEED = int(os.environ.get("RTA_FUZZ_SEED", "20261215"))
WINDOW = 64  # queries in flight at once
SVC = "fz"
SC = make_scenario()
AGENTS = list(SC.agents)  # agent1..agent3; agent3 also streams
STREAMER = "agent3"
N_STEPS = 200  # valid steps, one after each chunk of the corpus
FLOOR_SEQ, FLOOR_T = 1_000_000, 1000.0  # the valid traffic's first seq and t: every regression below is refused
MESSAGE_MAX = 512  # docs/protocol.md, "Errors"
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
DOCUMENTED_CODES = frozenset(re.findall(r"^\| `([a-z_]+)` \|", DOC.read_text().split("## Errors\n", 1)[1].split("\n## ", 1)[0],
                                        flags=re.M))
JSON_ENCODINGS = [None, "application/json", "zenoh/bytes", "text/plain"]  # docs/protocol.md, "Encodings": JSON rows
BAD_ENCODINGS = ["text/json", "zenoh/string", "APPLICATION/JSON", "application/json;charset=utf-8",
                 "application/json;charset=utf-16", "application/x-msgpack", "application/xml", "application/cbor",
                 "text/csv", "application/msgpack;v=1", "Application/Msgpack", "zenoh/serialized"]
STATUS_ONLY, DROPPED = "status-only", "dropped"  # what a wildcard query / put gets
WILDCARD_QUERY_KEYS = ["rta/**", "**", f"rta/{SVC}/**", f"rta/{SVC}/*/filter", f"rta/{SVC}/*/reset", f"rta/{SVC}/*",
                       f"rta/{SVC}/agent1/*", "rta/*/agent1/filter", f"rta/{SVC}/**/reset", f"rta/{SVC}/agent$*/filter"]
WILDCARD_PUT_KEYS = [f"rta/{SVC}/*/state", f"rta/{SVC}/*/desired", f"rta/{SVC}/**", "rta/**", f"rta/*/{STREAMER}/desired"]


@dataclass(frozen=True)
class Case:
    kind: str  # the malformation (in failure messages)
    op: str  # "query" or "put"
    key: str
    payload: bytes
    encoding: str | None
    expect: str | None  # the error code the malformation decides; None: any documented code; or STATUS_ONLY / DROPPED


# ====================================================================== the corpus
def _key(agent: str, target: str) -> str:
    return f"rta/{SVC}/reset" if (target, agent) == ("reset", None) else f"rta/{SVC}/{agent}/{target}"


def _base(target: str, rng: random.Random) -> dict:
    """A message of ``target`` that would be accepted: seq above every valid one, t inside the window."""
    seq, t = FLOOR_SEQ + 10_000_000 + rng.randrange(10**6), FLOOR_T + rng.uniform(0.0, 10.0)
    if target == "filter":
        return {"v": 1, "seq": seq, "t": t, "x": [rng.uniform(-5, 5) for _ in range(SC.state_dim)],
                "u_des": [rng.uniform(-1, 1), rng.uniform(-1, 1)], "dt": 0.05}
    if target == "desired":
        return {"v": 1, "seq": seq, "t": t, "u_des": [rng.uniform(-1, 1), 0.0], "dt": 0.05}
    if target == "state":
        return {"v": 1, "t": t, "x": [rng.uniform(-5, 5), 0.0], "shared": [10.0]}
    return {"v": 1}  # reset


# the fields each message has, in the order the service checks them: (name, kind, allowed lengths)
FIELDS = {
    "filter": [("v", "version", None), ("seq", "seq", None), ("t", "time", None), ("x", "vector", (SC.state_dim,)),
               ("u_des", "vector", (2,)), ("dt", "period", None), ("strict_json", "flag", None)],
    "desired": [("v", "version", None), ("seq", "seq", None), ("t", "time", None), ("u_des", "vector", (2,)),
                ("dt", "period", None), ("strict_json", "flag", None)],
    "state": [("v", "version", None), ("t", "time", None), ("x", "vector", (2, SC.state_dim)), ("shared", "vector", (1,))],
    "reset": [("v", "version", None)],
}
WRONG_TYPES = {
    "version": ["1", 1.0, True, None, [1], {"v": 1}, 2, 0, -1, 2**40],
    "seq": ["5", 5.5, float(FLOOR_SEQ + 10**7), True, None, [1], {"a": 1}, "NaN"],
    "time": ["1.0", True, None, [1.0], {"t": 1.0}, "Infinity"],
    "period": ["0.05", False, None, [0.05], {"dt": 0.05}],
    "vector": ["abc", 1.0, None, {"x": 1}, True],
    "flag": [1, 0, "true", None, [True], {"a": True}],
}
BAD_ELEMENTS = ["0.5", True, None, [0.5], {"e": 0.5}]
NONFINITE = [math.nan, math.inf, -math.inf]
BEYOND = ["1" + "0" * 400, "-" + "9" * 401, "7" * 5000, "1e400", "-2.5e999", "1" * 400 + ".5"]


def _encode(msg, rng: random.Random, codec: str | None = None) -> tuple[bytes, str | None]:
    codec = codec or rng.choice([P.JSON, P.JSON, P.MSGPACK])
    if codec == P.MSGPACK:
        return msgpack.packb(msg, use_bin_type=True), P.MSGPACK
    return json.dumps(msg, separators=(",", ":"), allow_nan=True).encode(), rng.choice(JSON_ENCODINGS)


def _with_literal(msg: dict, field: str, literal: str, index: int | None) -> bytes:
    """JSON text of ``msg`` with one number written as ``literal`` (no Python value holds it)."""
    msg = json.loads(json.dumps(msg))
    if index is None:
        msg[field] = "__LITERAL__"
    else:
        msg[field][index] = "__LITERAL__"
    return json.dumps(msg, separators=(",", ":")).replace('"__LITERAL__"', literal).encode()


def _field_case(target: str, rng: random.Random) -> tuple[str, bytes, str | None, str | None]:
    """One field of a valid message made wrong: (kind, payload, encoding, expected code)."""
    msg = _base(target, rng)
    # (a state's optional "shared" is drawn half as often as the other fields)
    name, kind, lengths = rng.choice([f for f in FIELDS[target] if target != "state" or f[0] != "shared" or rng.random() < 0.5])
    how = rng.choice(["type", "missing", "length", "element", "nonfinite", "beyond", "range", "regression", "dt"])
    code = P.E_VERSION if kind == "version" else P.E_TYPE
    if how == "missing" and kind not in ("flag",) and name != "shared":
        del msg[name]
        return f"missing.{name}", *_encode(msg, rng), P.E_MISSING
    if how == "length" and kind == "vector":
        n = rng.choice([k for k in (0, 1, 3, 5, 6, 8, 13, 14, 100) if k not in lengths])
        msg[name] = [0.5] * n
        return f"length.{name}", *_encode(msg, rng), P.E_LENGTH
    if how == "element" and kind == "vector":
        n = rng.choice(lengths) if name != "x" or target != "state" else 2
        msg[name] = [0.5] * n
        msg[name][rng.randrange(n)] = rng.choice(BAD_ELEMENTS)
        return f"element.{name}", *_encode(msg, rng), P.E_TYPE
    if how == "nonfinite" and kind in ("time", "period", "vector"):
        bad = rng.choice(NONFINITE)
        if kind == "vector":
            msg[name][rng.randrange(len(msg[name]))] = bad
        else:
            msg[name] = bad
        return f"nonfinite.{name}", *_encode(msg, rng), P.E_NONFINITE
    if how == "beyond" and kind in ("seq", "time", "period", "vector"):
        literal = rng.choice(BEYOND)
        index = rng.randrange(len(msg[name])) if kind == "vector" else None
        return f"beyond.{name}", _with_literal(msg, name, literal, index), rng.choice(JSON_ENCODINGS), P.E_TYPE
    if how == "range" and kind == "seq":
        codec = rng.choice([P.JSON, P.MSGPACK])
        msg[name] = rng.choice([-1, -(2**63), 2**53, 2**53 + 1, 2**63] + ([2**64 - 1] if codec == P.MSGPACK else []))
        return "range.seq", *_encode(msg, rng, codec), P.E_RANGE
    if how == "range" and kind == "time":
        msg[name] = rng.choice([1e308, -1e308, 1.0000001e10, -2e10, 5e300])
        return "range.t", *_encode(msg, rng), P.E_RANGE
    if how == "regression" and target in ("filter", "desired") and kind == "seq":
        msg["seq"] = rng.randrange(FLOOR_SEQ)
        return "regression.seq", *_encode(msg, rng), P.E_SEQ
    if how == "regression" and kind == "time":
        msg["t"] = rng.uniform(-1e9, FLOOR_T - 1.0)  # older than every valid t (seq, where there is one, is after)
        return "regression.t", *_encode(msg, rng), P.E_TIME
    if how == "dt" and kind == "period":
        msg[name] = rng.choice([0.0, -0.0, -1.0, -5e-324, -1e300])
        return "dt", *_encode(msg, rng), P.E_DT
    # the fallback: a wrong type (an absent or null "shared" is no error: the state then carries none)
    msg[name] = rng.choice([w for w in WRONG_TYPES[kind] if not (name == "shared" and w is None)])
    if kind == "version" and msg[name] is None and rng.random() < 0.5:
        del msg[name]
        return "missing.v", *_encode(msg, rng), P.E_MISSING
    return f"type.{name}", *_encode(msg, rng), code


def _deep(depth: int, codec: str) -> bytes:
    if codec == P.MSGPACK:
        return b"\x81\xa1v" + b"\x91" * depth + b"\x01"
    return b'{"v":' + b"[" * depth + b"1" + b"]" * depth + b"}"


def _bytes_case(target: str, rng: random.Random) -> tuple[str, bytes, str | None, str | None]:
    """A malformation of the bytes or the encoding rather than of one field."""
    good, enc = _encode(_base(target, rng), rng)
    codec = P.MSGPACK if enc == P.MSGPACK else P.JSON
    text = json.dumps(_base(target, rng), separators=(",", ":"))
    how = rng.choice(["encoding", "bom", "utf16", "utf32", "trailing", "truncated", "truncated", "random", "random",
                      "not_object", "deep", "empty"])
    if how == "encoding":
        return "encoding", good, rng.choice(BAD_ENCODINGS), P.E_ENCODING
    if how == "bom":
        return "bom", b"\xef\xbb\xbf" + text.encode(), rng.choice(JSON_ENCODINGS), P.E_DECODE
    if how in ("utf16", "utf32"):
        return how, text.encode(rng.choice([how.replace("utf", "utf-"), how.replace("utf", "utf-") + "-le",
                                            how.replace("utf", "utf-") + "-be"])), rng.choice(JSON_ENCODINGS), P.E_DECODE
    if how == "trailing":
        return "trailing", good + rng.choice([b" {}", b"\xc0", b"x", b"[1]", b"\x00"]), enc, P.E_DECODE
    if how == "truncated":
        return "truncated", good[: rng.randrange(len(good))], enc, P.E_DECODE
    if how == "random":
        return "random", rng.randbytes(rng.randrange(1, 300)), rng.choice([None, P.JSON, P.MSGPACK]), None
    if how == "not_object":
        body, enc = _encode(rng.choice([[1, 2], 3, 2.5, "v", None, True, [{"v": 1}], []]), rng)
        return "not_object", body, enc, P.E_NOT_OBJECT
    if how == "deep":
        return "deep", _deep(rng.randrange(5_000, 60_000), codec), enc, P.E_DECODE
    return "empty", b"", enc, P.E_DECODE


def _huge_case(target: str, rng: random.Random) -> tuple[str, bytes, str | None, str | None]:
    msg = _base(target, rng)
    how = rng.choice(["long_vector", "long_string", "random_mb"]) if target != "reset" else rng.choice(["long_string", "random_mb"])
    if how == "long_vector":
        name = "x" if target in ("filter", "state") else "u_des"
        msg[name] = [0.25] * rng.randrange(200_000, 400_000)
        return "huge.vector", *_encode(msg, rng), P.E_LENGTH
    if how == "long_string":
        msg["v"] = "v" * rng.randrange(1_000_000, 3_000_000)
        return "huge.string", *_encode(msg, rng), P.E_VERSION
    return "huge.random", rng.randbytes(rng.randrange(1_000_000, 2_000_000)), rng.choice([None, P.MSGPACK]), None


def _one(rng: random.Random, i: int) -> Case:
    r = rng.random()
    if r < 0.015:  # wildcards: valid payloads on keys with a wildcard chunk
        if rng.random() < 0.6:
            body, enc = _encode(_base(rng.choice(["filter", "reset"]), rng), rng)
            return Case("wildcard.query", "query", rng.choice(WILDCARD_QUERY_KEYS), body, enc, STATUS_ONLY)
        body, enc = _encode(_base(rng.choice(["state", "desired"]), rng), rng)
        return Case("wildcard.put", "put", rng.choice(WILDCARD_PUT_KEYS), body, enc, DROPPED)
    target = rng.choices(["filter", "state", "desired", "reset"], [0.55, 0.17, 0.17, 0.11])[0]
    agent = rng.choice(AGENTS)
    if target == "reset" and rng.random() < 0.4:
        agent = None  # the every-agent reset key
    if rng.random() < 0.03:  # a key naming an agent nobody serves, with a valid message
        nobody = rng.choice(["nobody", "agent4", "agent0", "AGENT1", "agent1_", "deputy1"])
        body, enc = _encode(_base(target, rng), rng)
        return Case(f"unknown_agent.{target}", "put" if target in ("state", "desired") else "query",
                    _key(nobody, target), body, enc, P.E_UNKNOWN_AGENT)
    if i % 1000 == 999:
        kind, body, enc, code = _huge_case(target, rng)
    elif rng.random() < 0.55:
        kind, body, enc, code = _field_case(target, rng)
    else:
        kind, body, enc, code = _bytes_case(target, rng)
    return Case(f"{target}.{kind}", "put" if target in ("state", "desired") else "query", _key(agent, target), body, enc, code)


def corpus(seed: int, n: int) -> list[Case]:
    """``n`` malformed messages, the same ones for the same seed."""
    rng = random.Random(seed)
    return [_one(rng, i) for i in range(n)]


# ====================================================================== valid traffic
def valid_steps() -> list[list[tuple]]:
    """The valid traffic, step by step: ("query", key, payload, encoding) and ("stream", seq, state, desired).
    agent1 walks into the wall (interventions, then the demo filter's latch), agent2 speaks msgpack and
    asks for strict JSON, agent1 retries a request now and then (the cached reply), agent3 streams."""
    x = SC.initial_state()
    x[SC.agent_slices[STREAMER]] = [9.0, 0.0]  # the streamer's own part, the same in every state it sends
    steps = [[("put", _key(a, "state"), P.dumps({"v": 1, "t": FLOOR_T, "x": x.tolist()}), P.JSON) for a in AGENTS]]
    for k in range(N_STEPS):
        seq, t = FLOOR_SEQ + k, FLOOR_T + 0.05 * k
        x1 = x.copy()
        x1[0] = 8.0 + 2.5 * k / N_STEPS  # towards (and past) the wall at 10
        step = [("query", _key("agent1", "filter"), P.dumps(P.filter_request(seq, t, x1, [1.0, 0.3], SC.dt)), P.JSON)]
        if k % 10 == 9:
            step.append(step[0])  # an identical retry: the cached reply
        m2 = P.filter_request(seq, t, x1, [0.5 - k / N_STEPS, -0.2], SC.dt)
        m2["strict_json"] = k % 2 == 0
        step.append(("query", _key("agent2", "filter"), P.dumps(m2, P.MSGPACK), P.MSGPACK))
        # the own part's value stays: a state and the desired sent after it are handled by two threads
        # of the service, in either order (tests/test_service_faults.py, the xfail on stream order)
        state = P.dumps({"v": 1, "t": t, "x": [9.0, 0.0], "shared": [10.0]})
        desired = P.dumps({"v": 1, "seq": seq, "t": t, "u_des": [0.5 + 2.0 * k / N_STEPS, 0.1], "dt": SC.dt,
                           "strict_json": k % 3 == 0})
        step.append(("stream", seq, state, desired))
        steps.append(step)
    return steps


class Safe:
    """The ``safe`` messages of every agent, as they arrive."""

    def __init__(self):
        self.items, self.cv = [], threading.Condition()

    def __call__(self, sample):
        if "*" in str(sample.key_expr):  # the corpus' own puts on wildcard keys reach this subscriber too
            return
        with self.cv:
            self.items.append((str(sample.key_expr), P.loads(sample.payload.to_bytes(), P.normalize_encoding(str(sample.encoding)))))
            self.cv.notify_all()

    def wait_seq(self, seq: int, timeout: float = 10.0):
        end = time.monotonic() + timeout
        with self.cv:
            while not any(m.get("seq") == seq for _, m in self.items):
                left = end - time.monotonic()
                assert left > 0, f"no safe message with seq {seq}; last: {self.items[-2:]}"
                self.cv.wait(min(left, 0.05))


def _get_kwargs(payload: bytes, encoding: str | None, timeout: float) -> dict:
    kw = {"payload": payload, "timeout": timeout}
    if encoding is not None:
        kw["encoding"] = zenoh.Encoding(encoding)
    return kw


def _one_reply(session, key: str, payload: bytes, encoding: str | None):
    replies = list(session.get(key, **_get_kwargs(payload, encoding, 10.0)))
    assert len(replies) == 1, (key, replies)
    return replies[0]


def _strip(reply: dict) -> dict:
    return {k: v for k, v in reply.items() if k != "latency_us"}


def run_valid(session, safe: Safe, between=None) -> list:
    """Send the valid traffic step by step (``between(i)`` before step i); the answers, latency left out."""
    answers = []
    for i, step in enumerate(valid_steps()):
        if between is not None:
            between(i)
        for op in step:
            if op[0] == "put":
                session.put(op[1], op[2], encoding=zenoh.Encoding(op[3]), congestion_control=zenoh.CongestionControl.BLOCK)
            elif op[0] == "query":
                r = _one_reply(session, op[1], op[2], op[3])
                assert r.ok is not None, (op[1], r.err.payload.to_bytes())
                answers.append(_strip(P.loads(r.ok.payload.to_bytes(), P.normalize_encoding(str(r.ok.encoding)))))
            else:
                _, seq, state, desired = op
                for key, body in ((_key(STREAMER, "state"), state), (_key(STREAMER, "desired"), desired)):
                    session.put(key, body, encoding=zenoh.Encoding(P.JSON), congestion_control=zenoh.CongestionControl.BLOCK)
                safe.wait_seq(seq)
    with safe.cv:
        answers.append([(k, _strip(m)) for k, m in safe.items])
    return answers


# ====================================================================== sending the corpus
class Sender:
    """The corpus over one session: queries with ``WINDOW`` in flight, puts with blocking congestion control."""

    def __init__(self, session):
        self.session = session
        self.window = threading.BoundedSemaphore(WINDOW)
        self.replies: dict[int, list] = {}
        self.pending = 0
        self.cv = threading.Condition()

    def _handler(self, i: int):
        got = self.replies.setdefault(i, [])

        def on_reply(reply):
            try:
                if reply.ok is not None:
                    got.append(("ok", str(reply.ok.key_expr), reply.ok.payload.to_bytes(), str(reply.ok.encoding)))
                else:
                    got.append(("err", None, reply.err.payload.to_bytes(), str(reply.err.encoding)))
            except Exception as exc:  # noqa: BLE001 - recorded, so the test fails naming it
                got.append(("broken", None, repr(exc).encode(), None))

        def on_done():
            with self.cv:
                self.pending -= 1
                self.cv.notify_all()
            self.window.release()

        return zenoh.handlers.Callback(on_reply, on_done)

    def send(self, i: int, case: Case):
        if case.op == "put":
            kw = {"congestion_control": zenoh.CongestionControl.BLOCK}
            if case.encoding is not None:
                kw["encoding"] = zenoh.Encoding(case.encoding)
            self.session.put(case.key, case.payload, **kw)
            return
        self.window.acquire()
        with self.cv:
            self.pending += 1
        self.session.get(case.key, self._handler(i), **_get_kwargs(case.payload, case.encoding, 20.0))

    def drain(self, timeout: float = 60.0):
        end = time.monotonic() + timeout
        with self.cv:
            while self.pending:
                left = end - time.monotonic()
                assert left > 0, f"{self.pending} queries never finished"
                self.cv.wait(min(left, 0.1))


# ====================================================================== the run
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same valid traffic sent to a fresh service and, with the corpus interleaved, to a fuzzed one."""
    logs = tmp_path_factory.mktemp("fuzz-logs")
    ports = free_port(), free_port()
    procs = [serve(logs, port, "--filter-kind", "demo", "--service-name", SVC, "--deadline", "120") for port in ports]
    clients = []
    try:
        for proc, port in zip(procs, ports):
            clients.append(RTAClient(connect=[ep(port)], service=SVC, timeout=5.0))
            clients[-1].wait_ready(READY_TIMEOUT)
            proc.wait_line("READY")
        fresh, fuzzed = clients
        result = {"corpus": corpus(SEED, FUZZ_N)}
        fresh_safe = Safe()
        fresh.session.declare_subscriber(f"rta/{SVC}/*/safe", fresh_safe)
        fresh.status()  # a round trip: the subscription is in place
        result["fresh"] = run_valid(fresh.session, fresh_safe)
        result["fresh_status"] = fresh.status()

        errors = []

        def on_error(sample):
            if "*" not in str(sample.key_expr):  # not one of the corpus' own wildcard puts
                errors.append((str(sample.key_expr), P.parse_error(sample.payload.to_bytes())[0]))

        fuzzed.session.declare_subscriber(f"rta/{SVC}/*/error", on_error)
        safe = Safe()
        fuzzed.session.declare_subscriber(f"rta/{SVC}/*/safe", safe)
        fuzzed.status()
        sender = Sender(fuzzed.session)
        cases = result["corpus"]
        chunk = math.ceil(len(cases) / N_STEPS)

        def between(i):  # step 0 (the first states) sets every floor; the corpus goes in after it
            if i >= 2:
                for j in range((i - 2) * chunk, min(len(cases), (i - 1) * chunk)):
                    sender.send(j, cases[j])

        t0 = time.monotonic()
        result["fuzzed"] = run_valid(fuzzed.session, safe, between)
        for j in range((N_STEPS - 1) * chunk, len(cases)):
            sender.send(j, cases[j])
        sender.drain()
        result["seconds"] = time.monotonic() - t0
        result["replies"] = sender.replies
        n_stream = sum(c.op == "put" and c.expect != DROPPED for c in cases)
        end = time.monotonic() + 10.0
        while len(errors) < n_stream and time.monotonic() < end:
            time.sleep(0.05)
        result["errors"] = list(errors)
        result["alive"] = procs[1].p.poll() is None
        result["fuzzed_status"] = fuzzed.status()
        result["stderr"] = procs[1].stderr()
        yield result
    finally:
        for c in clients:
            c.close()
        for p in procs:
            p.stop()


def test_the_corpus_covers_every_malformation(runs):
    cases = runs["corpus"]
    assert len(cases) >= 10_000 and len(cases) == FUZZ_N
    kinds = {c.kind for c in cases}
    for target in ("filter", "state", "desired", "reset"):
        for how in ("encoding", "bom", "utf16", "utf32", "trailing", "truncated", "random", "not_object", "deep", "empty"):
            assert f"{target}.{how}" in kinds, (target, how)
    for kind in ("filter.beyond.seq", "filter.beyond.t", "filter.beyond.x", "filter.range.seq", "filter.range.t",
                 "filter.nonfinite.x", "filter.nonfinite.dt", "filter.regression.seq", "filter.regression.t", "filter.dt",
                 "filter.type.strict_json", "filter.element.x", "filter.length.u_des", "filter.missing.dt",
                 "state.regression.t", "state.length.x", "state.length.shared", "desired.regression.seq", "desired.dt",
                 "reset.type.v", "reset.missing.v", "wildcard.query", "wildcard.put", "unknown_agent.filter",
                 "unknown_agent.state", "unknown_agent.reset"):
        assert kind in kinds, kind
    assert {c.kind.split(".", 1)[1] for c in cases if c.kind.endswith(("huge.vector", "huge.string", "huge.random"))} \
        == {"huge.vector", "huge.string", "huge.random"}
    assert {c.encoding for c in cases if c.kind.endswith(".encoding")} == set(BAD_ENCODINGS)
    assert corpus(SEED, 50) == cases[:50]  # seeded: the same corpus every run


def test_the_service_survives_the_corpus(runs):
    assert runs["alive"], runs["stderr"]
    assert runs["fuzzed_status"]["service"] == SVC
    assert "Traceback" not in runs["stderr"], runs["stderr"]
    codes = collections.Counter(runs["fuzzed_status"]["service_errors"])
    for c in runs["fuzzed_status"]["counters"].values():
        codes.update(c["error_codes"])
    assert P.E_INTERNAL not in codes and set(codes) <= DOCUMENTED_CODES, codes
    print(f"\n{len(runs['corpus'])} malformed messages in {runs['seconds']:.1f} s with the valid traffic")


def test_every_malformed_query_gets_one_documented_error_and_never_a_command(runs):
    wrong = []
    for i, case in enumerate(runs["corpus"]):
        if case.op != "query":
            continue
        got = runs["replies"].get(i, [])
        if case.expect == STATUS_ONLY:  # the status reply on its own key, or no reply at all
            for kind, key, body, _ in got:
                status = json.loads(body) if kind == "ok" else {}
                if (kind, key, status.get("service"), "u" in status) != ("ok", f"rta/{SVC}/status", SVC, False):
                    wrong.append((case.kind, case.key, kind, body[:200]))
            continue
        if len(got) != 1 or got[0][0] != "err":
            wrong.append((case.kind, case.key, [(k, b[:120]) for k, _, b, _ in got]))
            continue
        _, _, body, enc = got[0]
        reply = P.loads(body, P.normalize_encoding(enc))
        code, message = reply.get("error"), reply.get("message", "")
        if code not in DOCUMENTED_CODES or (case.expect is not None and code != case.expect) or len(message) > MESSAGE_MAX:
            wrong.append((case.kind, case.key, case.expect, code, message[:200]))
    assert not wrong, f"{len(wrong)} wrong answers, e.g. {wrong[:5]}"


def test_every_malformed_stream_message_is_refused_and_counted(runs):
    cases = runs["corpus"]
    expected = collections.Counter(c.expect for c in cases if c.op == "put" and c.expect not in (DROPPED, None))
    got = collections.Counter(code for _, code in runs["errors"])
    n_stream = sum(c.op == "put" and c.expect != DROPPED for c in cases)
    assert len(runs["errors"]) == n_stream, (len(runs["errors"]), n_stream)  # one error message each, wildcard puts none
    assert set(got) <= DOCUMENTED_CODES
    assert all(got[code] >= n for code, n in expected.items()), (expected, got)
    # the service counted every malformed message (queries and puts, exact keys) as an error, no more, no fewer
    st, fresh = runs["fuzzed_status"], runs["fresh_status"]
    total = sum(st["service_errors"].values()) + sum(c["errors"] for c in st["counters"].values())
    total_fresh = sum(fresh["service_errors"].values()) + sum(c["errors"] for c in fresh["counters"].values())
    exact = sum(c.expect not in (STATUS_ONLY, DROPPED) for c in cases)
    assert total_fresh == 0 and total == exact, (total, exact)


def test_the_valid_traffic_gets_the_answers_a_fresh_service_gives(runs):
    fresh, fuzzed = runs["fresh"], runs["fuzzed"]
    assert len(fuzzed) == len(fresh) and fuzzed[-1] == fresh[-1]  # every safe message, in order; no other one
    assert [m["seq"] for _, m in fresh[-1]] == [FLOOR_SEQ + k for k in range(N_STEPS)]
    for i, (a, b) in enumerate(zip(fresh[:-1], fuzzed[:-1])):
        assert a == b, (i, a, b)
    assert sum(r["intervening"] for r in fresh[:-1]) > 50 and any("latched" in r["active"] for r in fresh[:-1])
    assert sum(m["intervening"] for _, m in fresh[-1]) > 50  # the stream's filter intervened, then latched
    for field in ("requests", "interventions", "fallbacks", "safe_published", "watchdog"):
        assert {a: c[field] for a, c in runs["fuzzed_status"]["counters"].items()} == \
               {a: c[field] for a, c in runs["fresh_status"]["counters"].items()}, field

"""Issue 15, "Protocol defects": each promise docs/protocol.md makes, tried on the service host
directly (it is transport-free) and over a real Zenoh session on 127.0.0.1.

1. a wildcard query (``get("rta/**")``) answers status only and changes nothing; reset acts only
   on its exact key with ``{"v": 1}``;
2. reset clears the seq and t bookkeeping of requests and streams;
3. seq and t are bounded, so one request cannot lock an agent out;
4. the encodings and payload forms are exactly the doc's tables;
5. the status reply carries the state layout;
6. ``intervening`` and ``active`` follow their documented definitions;
7. strict JSON replies on request.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
import re
import socket
import threading
import time

import msgpack
import numpy as np
import orjson
import pytest

from rta_service.service import protocol as P
from rta_service.service.client import RTAClient, RTARequestError
from rta_service.service.config import ServiceConfig, ZenohSettings
from rta_service.service.demo import DemoResult, make_scenario
from rta_service.service.host import ServiceHost

SC = make_scenario()
OUT_OF_RANGE = "out_of_range"  # docs/protocol.md's codes and limits, spelled out (not read from the code under test)
SEQ_MAX, T_ABS_MAX, T_STEP_MAX = 2**53 - 1, 1e10, 3600.0
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_host(scenario=None, **cfg) -> ServiceHost:
    cfg.setdefault("filter_kind", "demo")
    return ServiceHost(scenario or make_scenario(), ServiceConfig(scenario="demo", warmup=False, **cfg))


def request(seq, t, u=(0.1, 0.0), x=None, **extra) -> dict:
    msg = P.filter_request(seq, t, SC.initial_state() if x is None else x, list(u), SC.dt)
    msg.update(extra)
    return msg


def ask(host, msg, enc=P.JSON, agent="agent1"):
    """(ok, decoded reply or error code) of one filter request."""
    body = msg if isinstance(msg, bytes) else P.dumps(msg, enc)
    ok, out, out_enc = host.handle_filter(agent, body, enc)
    return (ok, P.loads(out, out_enc)) if ok else (ok, P.parse_error(out, out_enc)[0])


def state_msg(agent, t, x=None):
    x = SC.initial_state() if x is None else x
    return P.dumps({"v": 1, "t": t, "x": x[SC.agent_slices[agent]].tolist(), "shared": x[SC.shared_slice].tolist()})


class RawOutlet:
    """Keeps the bytes the host publishes unasked."""

    def __init__(self):
        self.safe, self.errors = [], []

    def publish_safe(self, agent, body, encoding):
        self.safe.append((agent, body, encoding))
        return True

    def publish_error(self, agent, body):
        self.errors.append((agent, P.parse_error(body)[0]))

    def instance_id(self):
        return None

    def replica(self):
        return None


# ====================================================================== 1. wildcards and reset
def test_reset_acts_only_on_a_valid_v1_payload():
    host = demo_host()
    assert ask(host, request(5, 1.0))[0]
    refused = {b'{"v":2}': P.E_VERSION, b"junk": P.E_DECODE, b"[1]": P.E_NOT_OBJECT, b"{}": P.E_MISSING,
               '{"v":1}'.encode("utf-16"): P.E_DECODE}
    for body, code in refused.items():
        ok, out = host.handle_reset(None, body, None)
        assert not ok and P.parse_error(out)[0] == code, body
        ok, out = host.handle_reset(["agent1"], body, None)
        assert not ok and P.parse_error(out)[0] == code, body
    ok, out = host.handle_reset(None, b'{"v":1}', "application/xml")
    assert not ok and P.parse_error(out)[0] == P.E_ENCODING
    assert host.agents["agent1"].last_seq == 5  # nothing was reset
    assert ask(host, request(4, 2.0)) == (False, P.E_SEQ)
    ok, out = host.handle_reset(["agent1"], msgpack.packb({"v": 1}), P.MSGPACK)
    assert ok and P.loads(out)["reset"] == ["agent1"] and host.agents["agent1"].last_seq is None
    assert ask(host, request(0, 0.0))[0]
    ok, out = host.handle_reset(None, b'{"v":1}', None)
    assert ok and P.loads(out)["reset"] == ["agent1", "agent2", "agent3"]
    for empty in (b"", None):  # no payload is not {"v": 1}: refused, nothing reset
        assert ask(host, request(1, 1.0))[0]
        ok, out = host.handle_reset(None, empty, None)
        assert not ok and P.parse_error(out)[0] == P.E_DECODE
        assert host.agents["agent1"].last_seq == 1


# ====================================================================== 2. reset clears t bookkeeping
def test_reset_clears_the_stream_and_request_time_bookkeeping():
    host = demo_host()
    host.attach(RawOutlet())
    for a in SC.agents:
        assert host.handle_state(a, state_msg(a, 100.0), None) is None
    desired = lambda seq, t: P.dumps({"v": 1, "seq": seq, "t": t, "u_des": [0.1, 0.0], "dt": SC.dt})  # noqa: E731
    assert host.handle_desired("agent1", desired(10, 100.0), None)["status"] == "ok"
    assert ask(host, request(11, 100.0))[0]
    assert host.handle_state("agent1", state_msg("agent1", 0.0), None) == P.E_TIME  # before the reset: a regression
    assert host.handle_reset(["agent1"], b'{"v":1}', None)[0]
    # a client that restarts its clock at 0 is served again, on the stream and the request path
    assert host.handle_state("agent1", state_msg("agent1", 0.0), None) is None
    r = host.handle_desired("agent1", desired(0, 0.0), None)
    assert r["status"] == "ok" and r["fallback"] is None, r
    assert ask(host, request(1, 0.5))[0]
    # a per-agent reset leaves the other agents' bookkeeping; a reset of all clears every part's t
    assert host.handle_state("agent2", state_msg("agent2", 0.0), None) == P.E_TIME
    assert host.handle_reset(None, b'{"v":1}', None)[0]
    assert all(host.handle_state(a, state_msg(a, 0.0), None) is None for a in SC.agents)


# ====================================================================== 3. bounded seq and t
BIG = "1" + "0" * 400


def _literal(field: str, literal: str) -> bytes:
    msg = request(1, 1.0)
    body = P.dumps(msg).decode()
    return re.sub(rf'"{field}":[^,}}]+', f'"{field}":{literal}', body).encode()


@pytest.mark.parametrize(
    "body,enc,code",
    [
        (P.dumps(request(2**63, 1.0)), P.JSON, OUT_OF_RANGE),
        (msgpack.packb(request(2**64 - 1, 1.0)), P.MSGPACK, OUT_OF_RANGE),
        (P.dumps(request(2**53, 1.0)), P.JSON, OUT_OF_RANGE),
        (P.dumps(request(-1, 1.0)), P.JSON, OUT_OF_RANGE),
        (P.dumps(request(1, 1e308)), P.JSON, OUT_OF_RANGE),
        (P.dumps(request(1, -1e308)), P.JSON, OUT_OF_RANGE),
        (P.dumps(request(1, 1.0e10 * (1 + 1e-15))), P.JSON, OUT_OF_RANGE),
        (P.dumps(request(1, 1.0 + T_STEP_MAX + 60.0)), P.JSON, OUT_OF_RANGE),  # too far ahead of t = 1
        (_literal("seq", BIG), P.JSON, P.E_TYPE),
        (_literal("seq", "18446744073709551616"), P.JSON, P.E_TYPE),  # 2**64: beyond 64 bits
        (_literal("t", BIG), P.JSON, P.E_TYPE),
        (_literal("dt", BIG), P.JSON, P.E_TYPE),
        (P.dumps(request(1, 1.0, strict_json=1)), P.JSON, P.E_TYPE),
    ],
)
def test_one_request_cannot_lock_an_agent_out(body, enc, code):
    host = demo_host()
    assert ask(host, request(0, 1.0))[0]  # the agent's floor: seq 0, t = 1
    ok, got = ask(host, body, enc)
    assert (ok, got) == (False, code)
    ok, out, _ = host.handle_filter("agent1", body, enc)
    assert "Error" not in P.parse_error(out, enc)[1]  # a typed message, not a Python exception's text
    # refused, so nothing moved: the next ordinary request is served
    ok, reply = ask(host, request(1, 1.5))
    assert ok and reply["seq"] == 1, reply
    assert host.status()["counters"]["agent1"]["error_codes"] == {code: 2}


def test_seq_and_t_limits_are_inclusive_and_a_paused_client_is_not_refused():
    host = demo_host()
    assert ask(host, request(SEQ_MAX - 1, -T_ABS_MAX))[0]
    assert ask(host, request(SEQ_MAX, -T_ABS_MAX + T_STEP_MAX))[0]  # the largest seq, the largest step
    host.reset()
    assert ask(host, request(0, T_ABS_MAX))[0]
    host.reset()
    assert ask(host, request(0, 0.0))[0]
    rt = host.agents["agent1"]
    rt.last_accepted_at -= 7200.0  # the client paused for two hours (its clock ran on)
    assert ask(host, request(1, 7200.0 + 10.0))[0]
    assert host.status()["limits"] == {"seq_max": SEQ_MAX, "t_abs_max": T_ABS_MAX, "t_step_max": T_STEP_MAX}
    assert (P.SEQ_MAX, P.T_ABS_MAX, P.T_STEP_MAX, P.E_RANGE) == (SEQ_MAX, T_ABS_MAX, T_STEP_MAX, OUT_OF_RANGE)


def test_one_state_message_cannot_lock_a_stream_out():
    host = demo_host()
    outlet = RawOutlet()
    host.attach(outlet)
    assert host.handle_state("agent1", state_msg("agent1", 1.0), None) is None
    assert host.handle_state("agent1", state_msg("agent1", 1e308), None) == OUT_OF_RANGE
    assert host.handle_state("agent1", state_msg("agent1", 1.0 + T_STEP_MAX + 60.0), None) == OUT_OF_RANGE
    assert host.handle_state("agent1", state_msg("agent1", 2.0), None) is None  # still served
    big_seq = P.dumps({"v": 1, "seq": 2**63, "t": 2.0, "u_des": [0.1, 0.0], "dt": SC.dt})
    assert host.handle_desired("agent1", big_seq, None) is None
    assert [code for _, code in outlet.errors] == [OUT_OF_RANGE] * 3


# ====================================================================== 4. encodings: the doc's tables
def _doc_table(header: str) -> list[tuple[str, str]]:
    """The rows of the table in docs/protocol.md, "Encodings", whose header row is ``header``."""
    section = DOC.read_text().split("## Encodings\n", 1)[1].split("\n## ", 1)[0]
    lines = section.splitlines()
    start = lines.index(header)
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows.append((cells[0], cells[1]))
    return rows


ENCODING_ROWS = _doc_table("| encoding | codec |")
PAYLOAD_ROWS = _doc_table("| payload | result |")


def _encoding_of(cell: str) -> str | None:
    return None if cell == "(none)" else re.match(r"`([^`]*)`", cell).group(1)


def _expected(cell: str) -> str | None:
    """None: served; else the error code named in the cell."""
    code = re.search(r"`([a-z_]+)`", cell)
    return code.group(1) if code else None


def test_the_encoding_table_is_the_codes_table():
    documented = {_encoding_of(e): c for e, c in ENCODING_ROWS}
    assert {e: c for e, c in documented.items() if c in ("JSON", "msgpack")} == {
        e: ("JSON" if c == P.JSON else "msgpack") for e, c in P.ENCODING_TABLE.items()}
    assert all(c in ("JSON", "msgpack", "`unsupported_encoding`") for c in documented.values())


@pytest.mark.parametrize("cell,codec", ENCODING_ROWS, ids=[e for e, _ in ENCODING_ROWS])
def test_each_encoding_row_on_the_host(cell, codec):
    host = demo_host()
    enc = _encoding_of(cell)
    wire = P.MSGPACK if codec == "msgpack" else P.JSON
    ok, out, out_enc = host.handle_filter("agent1", P.dumps(request(0, 0.0), wire), enc)
    if codec == "`unsupported_encoding`":
        assert not ok and P.parse_error(out, out_enc)[0] == P.E_ENCODING
    else:
        assert ok and out_enc == wire and P.loads(out, out_enc)["u"] == [0.1, 0.0]


def _payload(row: str) -> tuple[bytes, str]:
    good = request(0, 0.0)
    text = P.dumps(good).decode()
    builders = {
        "UTF-8 JSON object, no byte-order mark": lambda: (text.encode(), P.JSON),
        "JSON with `NaN` / `Infinity` / `-Infinity` literals in a number field":
            lambda: (text.replace('"t":0.0', '"t":NaN').encode(), P.JSON),
        "JSON integer literal beyond float64 (e.g. `1` followed by 400 zeros) in a number field":
            lambda: (re.sub(r'"x":\[[^,]+,', f'"x":[{BIG},', text, count=1).encode(), P.JSON),
        "UTF-8 JSON with a byte-order mark": lambda: (b"\xef\xbb\xbf" + text.encode(), P.JSON),
        "UTF-16 JSON": lambda: (text.encode("utf-16"), P.JSON),
        "UTF-32 JSON": lambda: (text.encode("utf-32"), P.JSON),
        "JSON followed by trailing bytes": lambda: (text.encode() + b" {}", P.JSON),
        "msgpack map, floats as float64": lambda: (msgpack.packb(good), P.MSGPACK),
        "msgpack map, floats as float32": lambda: (msgpack.packb(good, use_single_float=True), P.MSGPACK),
        "msgpack followed by trailing bytes": lambda: (msgpack.packb(good) + b"\xc0", P.MSGPACK),
    }
    assert set(builders) == {r for r, _ in PAYLOAD_ROWS}, "docs/protocol.md's payload table and this test differ"
    body, enc = builders[row]()
    assert (body, enc) == (text.encode(), P.JSON) or row != "UTF-8 JSON object, no byte-order mark"
    assert body != text.encode() or row == "UTF-8 JSON object, no byte-order mark"  # every other row altered it
    return body, enc


@pytest.mark.parametrize("row,result", PAYLOAD_ROWS, ids=[r for r, _ in PAYLOAD_ROWS])
def test_each_payload_row_on_the_host(row, result):
    host = demo_host()
    body, enc = _payload(row)
    ok, got = ask(host, body, enc)
    want = _expected(result)
    if want is None:
        assert ok, got
        assert got["u"] == [float(np.float32(0.1)) if "float32" in row else 0.1, 0.0]  # float32: widened exactly
    else:
        assert (ok, got) == (False, want)


# ====================================================================== 5. the state layout
def test_status_layout_builds_a_request_without_python():
    host = demo_host()
    ok, body = host.handle_status()
    layout = json.loads(body, parse_constant=lambda c: pytest.fail(f"non-JSON literal {c}"))["layout"]
    assert layout["state_dim"] == SC.state_dim and layout["control_dim"] == SC.control_dim
    assert [e["name"] for e in layout["state"]] == SC.state_names and {e["unit"] for e in layout["state"]} == {"m"}
    assert [e["part"] for e in layout["state"]] == ["agent1"] * 2 + ["agent2"] * 2 + ["agent3"] * 2 + ["shared"]
    assert layout["parts"] == {"agent1": [0, 1], "agent2": [2, 3], "agent3": [4, 5], "shared": [6]}
    assert [c["name"] for c in layout["control"]] == ["ux", "uy"] and layout["control"][0]["unit"] == "m/s"
    a1 = layout["agents"]["agent1"]
    assert a1 == {"slice": [0, 1], "control_lower": [-1.0, -1.0], "control_upper": [1.0, 1.0],
                  "constraints": ["wall"], "rows": ["wall", "latched"]}
    assert layout["fail_safe"] == "scenario" and layout["dt"] == SC.dt
    # a client that knows only the layout: x by entry name, u_des by control name, within the bounds
    values = {"agent1.px": 9.9, "p_max": 10.0}
    x = [values.get(e["name"], 0.0) for e in layout["state"]]
    u = [min(2.0, a1["control_upper"][c["index"]]) if c["name"] == "ux" else 0.0 for c in layout["control"]]
    ok, reply = ask(host, {"v": 1, "seq": 0, "t": 0.0, "x": x, "u_des": u, "dt": layout["dt"]})
    assert ok and reply["u"][0] == pytest.approx(0.2) and set(reply["values"]) == set(a1["constraints"])
    assert set(reply["active"]) <= set(a1["rows"])


def test_layout_of_a_zoo_scenario_comes_from_its_filters():
    from rta_service.zoo import get_scenario

    sc = get_scenario("docking-2d")
    host = ServiceHost(sc, ServiceConfig(scenario="docking-2d", warmup=False, fail_safe="zero"))
    layout = P.loads(host.handle_status()[1])["layout"]
    agent = sc.agents[0]
    filt = host.agents[agent].rta
    assert layout["agents"][agent] == {
        "slice": list(range(*sc.agent_slices[agent].indices(sc.state_dim))),
        "control_lower": filt.system.control_lower.tolist(), "control_upper": filt.system.control_upper.tolist(),
        "constraints": list(filt.constraint_names), "rows": list(filt.row_labels)}
    assert [(e["name"], e["unit"], e["part"]) for e in layout["state"]] == [
        ("x", "m", agent), ("y", "m", agent), ("vx", "m/s", agent), ("vy", "m/s", agent)]
    assert [(e["name"], e["unit"]) for e in layout["control"]] == [("Fx", "N"), ("Fy", "N")]
    assert layout["fail_safe"] == "zero" and layout["dt"] == sc.dt


def test_the_inspection_layout_names_every_entry():
    from rta_service.zoo import get_scenario

    sc = get_scenario("inspection", deputies=2)
    host = ServiceHost(sc, ServiceConfig(scenario="inspection", warmup=False))
    layout = P.loads(host.handle_status()[1])["layout"]
    names = [e["name"] for e in layout["state"]]
    assert names[:6] == ["deputy1.x", "deputy1.y", "deputy1.z", "deputy1.vx", "deputy1.vy", "deputy1.vz"]
    assert names[-1] == "theta_sun" and layout["state"][-1] == {"index": 12, "name": "theta_sun", "unit": "rad",
                                                                 "part": "shared"}
    assert layout["parts"]["deputy2"] == list(range(6, 12))


def test_a_scenario_with_labels_of_the_wrong_size_is_refused():
    import dataclasses

    from rta_service.zoo import integrators

    with pytest.raises(ValueError, match="state_names must be 2 strings"):
        dataclasses.replace(integrators.integrator(dim=1), state_names=["x"])


def test_an_unbounded_control_is_null_in_the_strict_status():
    from rta_service.service.demo import DemoBounds

    sc = make_scenario()
    make = sc.make_filter

    def unbounded(agent, kind="demo", **opts):
        f = make(agent, kind, **opts)
        f.system = DemoBounds(np.array([-np.inf, -1.0]), np.array([1.0, np.inf]))
        return f

    sc.make_filter = unbounded
    ok, body = demo_host(sc).handle_status()
    a1 = orjson.loads(body)["layout"]["agents"]["agent1"]  # orjson: strict JSON only
    assert ok and a1["control_lower"] == [None, -1.0] and a1["control_upper"] == [1.0, None]


# ====================================================================== 6. intervening and active
def test_intervening_and_active_follow_their_definitions():
    import jax.numpy as jnp

    from rta_service import BackupController

    creep = BackupController.stateless(lambda x, p: jnp.array([0.1, 0.0]), name="creep")
    host = demo_host(filter_kind="explicit_asif", filter_options={"backup": creep}, agents=["agent1"])
    x = SC.initial_state()
    # a fallback replaced the decision, and the backup happens to equal u_des: still intervening
    x[0] = 200.0  # far past the wall: ux <= 2 h = -380 is beyond the bounds, the QP is infeasible
    ok, r = ask(host, request(0, 0.0, u=(0.1, 0.0), x=x))
    assert ok and r["status"] == "infeasible" and r["fallback"] == "backup" and r["u"] == [0.1, 0.0]
    assert r["intervening"] is True and r["active"] == []
    # u_des on the wall row's boundary: the row binds, nothing moved: active, not intervening
    x[0] = 9.9  # ux <= 2 h = 0.2
    ok, r = ask(host, request(1, 1.0, u=(0.2, 0.0), x=x))
    assert ok and r["status"] == "ok" and r["fallback"] is None and r["u"] == pytest.approx([0.2, 0.0], abs=1e-9)
    assert r["intervening"] is False and r["active"] == ["wall"]
    assert host.status()["counters"]["agent1"]["interventions"] == 1


def test_a_custom_filters_fallback_result_is_intervening_without_rows():
    host = demo_host()
    host.agents["agent1"].rta.filter = lambda x, u, dt: DemoResult(np.asarray(u), False, ("wall",), {"wall": 1.0},
                                                                   {}, "infeasible", "backup")
    ok, r = ask(host, request(0, 0.0))
    assert ok and r["intervening"] is True and r["active"] == [] and r["u"] == [0.1, 0.0]


# ====================================================================== 7. strict JSON
def _nan_filter(host):
    host.agents["agent1"].rta.filter = lambda x, u, dt: DemoResult(np.asarray(u), False, (), {"wall": math.nan, "far": math.inf,
                                                                                              "ok": 1.0}, {})


def test_strict_json_replies_null_and_lists_the_nonfinite_fields():
    host = demo_host()
    _nan_filter(host)
    ok, out, _ = host.handle_filter("agent1", P.dumps(request(0, 0.0)), None)
    assert ok and b"NaN" in out and b"Infinity" in out  # the default: the literals, as before
    ok, out, _ = host.handle_filter("agent1", P.dumps(request(1, 0.0, strict_json=True)), None)
    reply = orjson.loads(out)  # orjson refuses NaN/Infinity: this is strict JSON
    assert ok and reply["values"] == {"wall": None, "far": None, "ok": 1.0}
    assert reply["nonfinite"] == ["values.wall", "values.far"] and reply["u"] == [0.1, 0.0]
    ok, out, _ = host.handle_filter("agent1", P.dumps(request(1, 0.0, strict_json=True)), None)  # the cached retry too
    assert orjson.loads(out) == reply
    ok, out, _ = host.handle_filter("agent1", P.dumps(request(2, 0.0, strict_json=False)), None)
    assert ok and "nonfinite" not in P.loads(out)
    # msgpack carries NaN natively and ignores the flag
    ok, out, _ = host.handle_filter("agent1", P.dumps(request(3, 0.0, strict_json=True), P.MSGPACK), P.MSGPACK)
    back = P.loads(out, P.MSGPACK)
    assert ok and math.isnan(back["values"]["wall"]) and "nonfinite" not in back
    # a finite strict reply still says so
    host2 = demo_host()
    ok, out, _ = host2.handle_filter("agent1", P.dumps(request(0, 0.0, strict_json=True)), None)
    assert orjson.loads(out)["nonfinite"] == []


def test_strict_json_on_the_safe_stream():
    host = demo_host()
    outlet = RawOutlet()
    host.attach(outlet)
    _nan_filter(host)
    for a in SC.agents:
        host.handle_state(a, state_msg(a, 0.0), None)
    host.handle_desired("agent1", P.dumps({"v": 1, "seq": 0, "t": 0.0, "u_des": [0.1, 0.0], "dt": SC.dt,
                                           "strict_json": True}), None)
    _, body, enc = outlet.safe[-1]
    assert enc == P.JSON and orjson.loads(body)["nonfinite"] == ["values.wall", "values.far"]


# ====================================================================== over Zenoh
@pytest.fixture(scope="module")
def zservice():
    """An in-process service (demo filter, name "pd", 0.3 s deadline) and a client on it; records
    every log line of the service (a callback's exception is logged, never raised)."""
    from rta_service.service.server import RTAServer

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("rta_service.service")
    logger.addHandler(handler)
    port = free_port()
    cfg = ServiceConfig(name="pd", scenario="demo", filter_kind="demo", warmup=False, deadline=0.3, watchdog_period=0.02,
                        zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"]))
    server = RTAServer(make_scenario(), cfg)
    server.start()
    client = RTAClient(connect=[f"tcp/127.0.0.1:{port}"], service="pd", timeout=2.0)
    try:
        client.wait_ready(30)
        yield server, client, records
    finally:
        client.close()
        server.stop()
        logger.removeHandler(handler)


class Collector:
    def __init__(self):
        self.items, self.cv = [], threading.Condition()

    def __call__(self, r):
        with self.cv:
            self.items.append((time.monotonic(), r))
            self.cv.notify_all()

    def wait_for(self, pred, timeout=3.0):
        end = time.monotonic() + timeout
        with self.cv:
            while not any(pred(t, r) for t, r in self.items):
                left = end - time.monotonic()
                assert left > 0, f"timed out; last: {[r.raw for _, r in self.items[-3:]]}"
                self.cv.wait(min(left, 0.05))


def test_a_wildcard_query_answers_status_only_and_the_watchdog_stays_armed(zservice):
    server, c, records = zservice
    c.reset()
    got = Collector()
    c.subscribe_safe("agent1", got)
    c.status()  # a round trip: the subscription is declared at the service
    x = SC.initial_state()
    for a in SC.agents:
        c.publish_state(a, 0.0, x[SC.agent_slices[a]], shared=x[SC.shared_slice])
    c.publish_desired("agent1", [0.1, 0.0], SC.dt, t=0.0, seq=1)
    assert c.filter("agent2", x, [0.1, 0.0], SC.dt, t=0.0, seq=5).status == "ok"
    # the state stops: the watchdog publishes agent1's fail-safe
    got.wait_for(lambda t, r: r.fallback == P.FALLBACK_WATCHDOG)
    errors_before = c.status()["service_errors"]
    body = P.dumps(request(6, 1.0))
    for key in ("rta/**", "**", "rta/pd/**", "rta/pd/*/reset", "rta/pd/*/filter", "rta/pd/agent2/*"):
        replies = list(c.session.get(key, payload=body, timeout=2.0))
        for reply in replies:
            assert reply.ok is not None, reply.err.payload.to_bytes()
            assert str(reply.ok.key_expr) == "rta/pd/status"
            assert orjson.loads(reply.ok.payload.to_bytes())["service"] == "pd"
        status_key = key in ("rta/**", "**", "rta/pd/**")
        assert len(replies) == (1 if status_key else 0), (key, len(replies))
    c.session.put("rta/pd/*/state", state_msg("agent1", 5.0))  # a put on a wildcard key: dropped
    c.session.put("rta/pd/*/desired", P.dumps({"v": 1, "seq": 9, "t": 5.0, "u_des": [0.1, 0.0], "dt": SC.dt}))
    swept = time.monotonic()
    # nothing was reset: agent1's watchdog still fires, agent2's bookkeeping is intact
    got.wait_for(lambda t, r: t > swept + 0.05 and r.fallback == P.FALLBACK_WATCHDOG)
    st = c.status()
    assert "agent1" in st["streaming"]["armed"] and st["service_errors"] == errors_before
    with pytest.raises(RTARequestError) as ei:
        c.filter("agent2", x, [0.1, 0.0], SC.dt, t=1.0, seq=5)
    assert ei.value.code == P.E_SEQ
    assert st["counters"]["agent2"]["requests"] == 1 and st["counters"]["agent1"]["errors"] == 0
    bad = [r for r in records if r.levelno >= logging.WARNING]
    assert not bad, [r.getMessage() for r in bad]
    c.reset()


def test_reset_over_zenoh_needs_the_exact_key_and_v1(zservice):
    server, c, records = zservice
    c.reset()
    x = SC.initial_state()
    assert c.filter("agent3", x, [0.1, 0.0], SC.dt, t=0.0, seq=7).status == "ok"
    err = list(c.session.get("rta/pd/agent3/reset", payload=b'{"v":2}', timeout=2.0))
    assert len(err) == 1 and err[0].err is not None and P.parse_error(err[0].err.payload.to_bytes())[0] == P.E_VERSION
    assert server.host.agents["agent3"].last_seq == 7
    ok = list(c.session.get("rta/pd/agent3/reset", payload=b'{"v":1}', timeout=2.0))
    assert len(ok) == 1 and orjson.loads(ok[0].ok.payload.to_bytes())["reset"] == ["agent3"]
    assert server.host.agents["agent3"].last_seq is None
    layout = c.status()["layout"]
    assert layout["parts"]["shared"] == [6] and layout["agents"]["agent3"]["slice"] == [4, 5]


def test_each_encoding_and_payload_row_over_zenoh(zservice):
    import zenoh

    server, c, records = zservice
    c.reset()
    seq = 0
    rows = [(cell, None if codec in ("JSON", "msgpack") else P.E_ENCODING, codec) for cell, codec in ENCODING_ROWS]
    for cell, want, codec in rows:
        enc = _encoding_of(cell)
        body = P.dumps(request(seq, float(seq)), P.MSGPACK if codec == "msgpack" else P.JSON)
        kwargs = {} if enc is None else {"encoding": zenoh.Encoding(enc)}
        replies = list(c.session.get("rta/pd/agent1/filter", payload=body, timeout=2.0, **kwargs))
        assert len(replies) == 1, cell
        if want is None:
            assert replies[0].ok is not None, (cell, replies[0].err.payload.to_bytes())
            seq += 1
        else:
            assert replies[0].err is not None and P.parse_error(replies[0].err.payload.to_bytes(), replies[0].err.encoding)[0] == want, cell
    c.reset()
    for row, result in PAYLOAD_ROWS:
        body, enc = _payload(row)
        replies = list(c.session.get("rta/pd/agent2/filter", payload=body, encoding=zenoh.Encoding(enc), timeout=2.0))
        want = _expected(result)
        assert len(replies) == 1, row
        if want is None:
            assert replies[0].ok is not None, (row, replies[0].err.payload.to_bytes())
            c.reset("agent2")
        else:
            assert P.parse_error(replies[0].err.payload.to_bytes(), replies[0].err.encoding)[0] == want, row


# ====================================================================== a served filter's word is checked
@pytest.mark.parametrize("bad", [[5.0, 0.0], [0.0, -1.0000001], [float("nan"), 0.0]])
def test_a_command_outside_the_filters_bounds_is_never_sent(bad):
    """The host checks every decided command against the agent filter's control bounds (a user's own
    filter may return anything): out of bounds or non-finite -> the internal-error fail-safe, reported."""
    host = demo_host()
    rt = host.agents["agent1"]
    real = rt.rta.filter

    def lying(x, u_des, dt):
        r = real(x, u_des, dt)
        r.u = np.asarray(bad, dtype=np.float64)
        return r

    rt.rta.filter = lying
    ok, reply = ask(host, request(1, 1.0))
    assert ok and reply["status"] == P.STATUS_FAIL_SAFE and reply["fallback"] == P.FALLBACK_INTERNAL, reply
    lo, hi = rt.rta.system.control_lower, rt.rta.system.control_upper
    assert np.all(np.asarray(reply["u"]) >= lo) and np.all(np.asarray(reply["u"]) <= hi)
    rt.rta.filter = real
    ok, reply = ask(host, request(2, 2.0))
    assert ok and reply["status"] == "ok"


def test_an_agent_named_team_is_refused_at_start_up():
    from rta_service.service.config import ConfigError

    sc = make_scenario()
    sc.agents = ["team", *sc.agents[1:]]
    sc.agent_slices = {("team" if a == "agent1" else a): s for a, s in sc.agent_slices.items()}
    with pytest.raises(ConfigError, match="may not be named 'team'"):
        demo_host(sc)

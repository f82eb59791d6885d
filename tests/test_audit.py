"""The decision audit log and ``rta-service replay`` (docs/audit.md, issue 15).

Real ``rta-service serve`` processes on free loopback ports (the numpy demo filter: it latches, so
replay must follow resets to recompute the same ``active`` rows), SIGTERM and SIGKILL; the writer's
failure side (a full disk, an unopenable path) and rotation in-process on a ServiceHost, which is
the same code without Zenoh.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import threading
import time

import numpy as np
import pytest

from rta_service.service import audit_format as F
from rta_service.service import cli as service_cli
from rta_service.service import protocol as P
from rta_service.service import replay as R
from rta_service.service.client import RTAClient, RTARequestError
from rta_service.service.config import ServiceConfig
from rta_service.service.demo import FAULT_TRIGGER, make_scenario
from rta_service.service.host import ServiceHost
from service_procs import DEMO, READY_TIMEOUT, ep, free_port, serve

SC = make_scenario()
X0 = SC.initial_state()
DT = 0.05
SMALL = [0.1, 0.0]  # well inside the bounds, far from the wall: the demo filter passes it (no latch)
BIG = [5.0, 0.0]  # clipped: an intervention, which latches the demo filter


def log_files(path: str) -> list[str]:
    d, base = os.path.split(path)
    return sorted((os.path.join(d, f) for f in os.listdir(d) if f == base or f.startswith(base + ".")),
                  key=lambda p: -F.read_log(p).header["file_index"])


def records_of(paths: list[str]) -> list[dict]:
    files = sorted((F.read_log(p) for p in paths), key=lambda f: f.header["file_index"])
    return [r for f in files for r in f.records]


def bits(values) -> list[bytes]:
    return [np.float64(v).tobytes() for v in values]


# ---------------------------------------------------------------- one audited service, SIGTERMed
@pytest.fixture(scope="module")
def audited_run(tmp_path_factory):
    """Traffic against an audited service whose writer never flushes on its own (1000 records,
    60 s): every record in the log was written by the SIGTERM drain."""
    tmp = tmp_path_factory.mktemp("audit")
    path = str(tmp / "audit.log")
    port = free_port()
    proc = serve(tmp, port, "--service-name", "aud", "--filter-kind", "demo", "--deadline", "0.3",
                 "--watchdog-period", "0.05", "--audit-log", path, "--audit-flush-records", "1000",
                 "--audit-flush-ms", "60000")
    client = RTAClient(connect=[ep(port)], service="aud", timeout=2.0)
    got: dict[int, object] = {}  # agent1's replies by seq
    refused = []
    try:
        client.wait_ready(READY_TIMEOUT)
        seq = 0
        for u in [SMALL] * 4 + [BIG] + [SMALL] * 3:  # pass, pass, ..., intervene (latch), latched ...
            seq += 1
            got[seq] = client.filter("agent1", X0, u, DT, t=seq * DT, seq=seq)
        seq += 1
        got[seq] = client.filter("agent1", X0, [FAULT_TRIGGER, 0.0], DT, t=seq * DT, seq=seq)  # internal_error
        with pytest.raises(RTARequestError) as ei:
            client.filter("agent1", X0, SMALL, DT, t=seq * DT, seq=1)  # seq_regression
        refused.append(ei.value.code)
        client.reset("agent1")
        after_reset = [client.filter("agent1", X0, SMALL, DT, t=k * DT, seq=k) for k in range(3)]
        # streaming: a desired command before any state (no_state), then state that goes stale (watchdog)
        safe = []
        client.subscribe_safe("agent2", safe.append)
        time.sleep(0.3)
        client.publish_desired("agent2", SMALL, DT, t=0.0, seq=0)
        client.publish_state("agent2", 0.0, X0)  # the full state: every part
        time.sleep(0.8)  # past the 0.3 s deadline: watchdog fail-safes every 0.05 s
        client.reset("agent2")  # disarms the watchdog
        time.sleep(0.2)
        status = client.status()
    finally:
        client.close()
        rc = proc.stop(signal.SIGTERM)
    return {"path": path, "rc": rc, "got": got, "after_reset": after_reset, "refused": refused, "safe": safe,
            "status": status, "stderr": open(proc.err_path).read()[-3000:]}


def test_sigterm_drains_every_decision_into_the_log(audited_run):
    run = audited_run
    assert run["rc"] == 0, run["stderr"]
    st = run["status"]["audit"]
    assert st["enabled"] and st["path"] == run["path"] and st["dropped"] == 0 and st["last_error"] is None
    assert st["records_written"] == 0  # nothing was flushed before SIGTERM: the drain wrote everything below
    recs = records_of(log_files(run["path"]))
    assert [r["record"] for r in recs] == list(range(len(recs)))
    a1 = [r for r in recs if r["agent"] == "agent1"]
    decided = [r for r in a1 if r["kind"] == F.DECIDE]
    counters = run["status"]["counters"]
    assert len(decided) == counters["agent1"]["requests"] == len(run["got"]) + len(run["after_reset"])
    for r in decided[:len(run["got"])]:  # every reply the client got is in the log, bit for bit
        reply = run["got"][r["seq"]]
        assert bits(r["u"]) == bits(reply.u) and r["active"] == list(reply.active) and r["status"] == reply.status
        assert r["fallback"] == reply.fallback and r["intervening"] == reply.intervening
        assert bits(r["x"]) == bits(X0) and r["dt"] == DT and r["t"] == r["seq"] * DT
    assert [r["fallback"] for r in decided].count(P.FALLBACK_INTERNAL) == 1
    assert "latched" in decided[len(run["got"]) - 2]["active"]  # latched before the reset ...
    assert all(r["active"] == [] for r in decided[len(run["got"]):])  # ... and not after it
    kinds = [r["kind"] for r in a1]
    # (a replica resets every agent when it takes the lead and when it steps down: logged too)
    kinds = kinds[kinds.index(F.DECIDE):len(kinds) - kinds[::-1].index(F.DECIDE)]
    assert kinds == [F.DECIDE] * len(run["got"]) + [F.REFUSED, F.RESET] + [F.DECIDE] * len(run["after_reset"])
    (ref,) = [r for r in a1 if r["kind"] == F.REFUSED]
    assert ref["code"] == "seq_regression" == run["refused"][0] and ref["seq"] == 1
    a2 = [r for r in recs if r["agent"] == "agent2"]
    (fs,) = [r for r in a2 if r["kind"] == F.FAIL_SAFE]  # the desired command before any state
    assert fs["fallback"] == P.FALLBACK_NO_STATE and fs["seq"] == 0 and fs["u"] == [0.0, 0.0]
    wd = [r for r in a2 if r["kind"] == F.WATCHDOG]
    assert len(wd) == counters["agent2"]["watchdog"] >= 3
    assert all(r["fallback"] == P.FALLBACK_WATCHDOG and r["u"] == [0.0, 0.0] for r in wd)
    assert all(r["instance"] == run["status"]["instance"]["zid"] for r in recs)
    header = F.read_log(run["path"]).header
    assert header["filter_kind"] == "demo" and header["scenario"] == DEMO and header["service"] == "aud"
    assert header["config"]["audit"]["flush_records"] == 1000


def test_replay_reports_every_decision_identical(audited_run, capsys):
    status = R.main(R.ReplayOptions(log_files(audited_run["path"]), json=True))
    report = json.loads(capsys.readouterr().out)
    assert status == 0, report
    assert report["differences"] == [] and report["gaps"] == [] and report["errors"] == []
    recs = records_of(log_files(audited_run["path"]))
    recomputable = [r for r in recs if r["kind"] in (F.DECIDE, F.FAIL_SAFE, F.WATCHDOG)]
    assert report["records"] == len(recs) and report["identical"] == report["compared"] == len(recomputable) >= 16


def _rewrite_record(src: str, dst: str, record: int, change) -> None:
    """Copy an audit file with one record changed and its frame's CRC recomputed (a valid log that lies)."""
    lf = F.read_log(src)
    assert lf.truncated_at is None
    for r in lf.records:
        if r["record"] == record:
            change(r)
    out = F.frame(lf.header) + F.frame(F.block(lf.records, instance=lf.records[0]["instance"]))
    open(dst, "wb").write(out)


def test_replay_names_the_one_altered_output(audited_run, tmp_path, capsys):
    (src,) = log_files(audited_run["path"])
    target = next(r for r in records_of([src]) if r["kind"] == F.DECIDE and r["seq"] == 3)
    dst = str(tmp_path / "altered.log")
    _rewrite_record(src, dst, target["record"], lambda r: r["u"].__setitem__(0, math.nextafter(r["u"][0], 1.0)))
    assert R.main(R.ReplayOptions([dst])) == 1
    out = capsys.readouterr().out
    status, report = R.replay([dst])
    assert status == 1
    (d,) = report["differences"]
    assert d["record"] == target["record"] and d["field"] == "u" and d["agent"] == "agent1" and d["seq"] == 3
    assert bits(d["recomputed"]) == bits(target["u"]) and bits(d["recorded"]) != bits(target["u"])
    assert f"DIFFERS record {target['record']} " in out


def test_replay_refuses_a_damaged_log(audited_run, tmp_path):
    (src,) = log_files(audited_run["path"])
    data = bytearray(open(src, "rb").read())
    data[len(data) // 2] ^= 0x40  # one bit inside a complete frame
    bad = tmp_path / "damaged.log"
    bad.write_bytes(bytes(data))
    status, report = R.replay([str(bad)])
    assert status == 2 and "CRC" in report["errors"][0]
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    assert R.replay([str(empty)])[0] == 2
    assert R.replay([str(tmp_path / "absent.log")])[0] == 2


def test_replay_tolerates_a_truncated_last_block(audited_run, tmp_path):
    """What a SIGKILL in the middle of a write leaves: a last frame cut short."""
    (src,) = log_files(audited_run["path"])
    cut = tmp_path / "cut.log"
    shutil.copy(src, cut)
    size = os.path.getsize(cut)
    with open(cut, "r+b") as fh:
        fh.truncate(size - 7)
    status, report = R.replay([str(cut)])
    assert status == 0, report
    assert report["records"] == 0 and any("truncated tail" in n for n in report["notes"])  # one block: all of it cut


def test_replay_cli_exit_status(audited_run, tmp_path):
    from rta_service import cli

    assert cli.main(["replay", *log_files(audited_run["path"])]) == 0
    assert cli.main(["replay", str(tmp_path / "absent.log")]) == 2


# ---------------------------------------------------------------- SIGKILL mid-traffic, rotation
K = 16


def test_sigkill_mid_traffic_loses_at_most_the_last_block(tmp_path):
    path = str(tmp_path / "k.log")
    port = free_port()
    proc = serve(tmp_path, port, "--service-name", "kill", "--filter-kind", "demo", "--audit-log", path,
                 "--audit-flush-records", str(K), "--audit-flush-ms", "60000", "--audit-max-bytes", "4096",
                 "--audit-keep", "3")
    client = RTAClient(connect=[ep(port)], service="kill", timeout=1.0)
    got: dict[int, object] = {}
    stop = threading.Event()

    def traffic():  # a control loop at about 200 Hz
        seq = 0
        while not stop.is_set():
            seq += 1
            try:
                got[seq] = client.filter("agent1", X0, SMALL, DT, t=seq * DT, seq=seq)
            except Exception:  # noqa: BLE001 - the service was killed
                return
            time.sleep(0.005)

    try:
        client.wait_ready(READY_TIMEOUT)
        th = threading.Thread(target=traffic, daemon=True)
        th.start()
        end = time.monotonic() + 30
        while len(got) < 8 * K + 5 and time.monotonic() < end:
            time.sleep(0.01)
        proc.stop(signal.SIGKILL)
        stop.set()
        th.join(10)
    finally:
        client.close()
        proc.stop()
    files = log_files(path)
    # rotated, the configured count kept (one fewer if the kill fell between two renames of a rotation)
    assert 2 <= len(files) <= 3 and F.read_log(files[-1]).header["file_index"] >= 4
    recs = records_of(files)
    seqs = [r["seq"] for r in recs]
    assert seqs == list(range(seqs[0], seqs[-1] + 1)) and seqs[0] > 1  # a contiguous run, its start rotated away
    answered = max(got)  # the last reply the client received (a later decision may be logged, its reply lost)
    assert seqs[-1] <= answered + 1
    for r in recs:
        if r["seq"] <= answered:
            assert bits(r["u"]) == bits(got[r["seq"]].u)
    lost = answered - seqs[-1]
    assert lost <= 2 * K, (answered, seqs[-1])  # the block filling plus, at worst, the one being written
    status, report = R.replay(files)
    assert status == 0, report
    assert report["identical"] == len(recs) and any("rotated away" in n for n in report["notes"])


# ---------------------------------------------------------------- in-process: rotation, failures
def _host(path: str, **audit) -> ServiceHost:
    cfg = ServiceConfig(scenario=DEMO, filter_kind="demo")
    cfg.audit.path = path
    for k, v in audit.items():
        setattr(cfg.audit, k, v)
    host = ServiceHost(make_scenario(), cfg)
    host.start()
    return host


def _decide(host: ServiceHost, n: int, agent="agent1", u=BIG, first: int = 0) -> list[bytes]:
    out = []
    for i in range(first, first + n):
        ok, body, _ = host.handle_filter(agent, P.dumps(P.filter_request(i, i * DT, X0, u, DT)), None)
        assert ok, body
        out.append(body)
    return out


def test_rotation_replays_across_files(tmp_path):
    path = str(tmp_path / "r.log")
    host = _host(path, flush_records=4, flush_ms=60000, max_bytes=4096, keep=100)

    def blocks_of_four(u, start):
        for i in range(start, start + 28, 4):
            _decide(host, 4, u=u, first=i)
            end = time.monotonic() + 10
            while host.audit.status()["pending"] and time.monotonic() < end:  # one block of four each
                time.sleep(0.001)

    blocks_of_four(BIG, 0)
    host.reset(["agent1"])
    blocks_of_four(SMALL, 0)
    host.stop()
    files = log_files(path)
    assert len(files) >= 4 and all(os.path.getsize(f) <= 4096 for f in files)
    assert len(records_of(files)) == 57
    status, report = R.replay(list(reversed(files)))  # given in any order
    assert status == 0 and report["identical"] == 56 and report["notes"] == [], report
    status, report = R.replay(files[:1] + files[2:])  # a file in between missing: a gap, not a pass
    assert status == 1 and report["gaps"]


def test_rotation_keeps_the_configured_count(tmp_path):
    path = str(tmp_path / "c.log")
    host = _host(path, flush_records=4, flush_ms=60000, max_bytes=4096, keep=3)
    for i in range(0, 80, 4):
        _decide(host, 4, u=SMALL, first=i)
        end = time.monotonic() + 10
        while host.audit.status()["pending"] and time.monotonic() < end:
            time.sleep(0.001)
    host.stop()
    assert sorted(os.listdir(tmp_path)) == ["c.log", "c.log.1", "c.log.2"]
    indices = [F.read_log(f).header["file_index"] for f in log_files(path)]
    assert indices == sorted(indices, reverse=True) and indices[0] >= 4 and indices == list(range(indices[0], indices[0] - 3, -1))
    status, report = R.replay(log_files(path))
    assert status == 0 and any("rotated away" in n for n in report["notes"]), report


def test_a_run_without_decisions_leaves_a_readable_log(tmp_path):
    path = str(tmp_path / "e.log")
    host = _host(path)
    host.stop()
    assert F.read_log(path).header["first_record"] == 0
    status, report = R.replay([path])
    assert status == 0 and report["records"] == 0 and report["errors"] == []


def test_a_new_run_keeps_the_previous_log(tmp_path):
    path = str(tmp_path / "p.log")
    for _ in range(2):
        host = _host(path, keep=5)
        _decide(host, 3)
        host.stop()
    files = log_files(path)
    assert len(files) == 2 and len({F.read_log(f).header["session"] for f in files}) == 2
    status, report = R.replay(files)
    assert status == 0 and len(report["runs"]) == 2 and report["identical"] == 6


def test_a_full_disk_drops_records_but_never_a_decision(tmp_path):
    host = _host("/dev/full", flush_records=1, flush_ms=5)
    bodies = _decide(host, 20)
    assert all(P.loads(b)["u"][0] <= 1.0 for b in bodies)  # decided (and bounded) though nothing was logged
    end = time.monotonic() + 10
    while host.status()["audit"]["dropped"] < 20 and time.monotonic() < end:
        time.sleep(0.01)
    st = host.status()["audit"]
    host.stop()
    assert st["dropped"] == 20 and st["records_written"] == 0
    assert "No space left" in st["last_error"]


def test_an_unopenable_path_is_a_start_up_error(tmp_path, capsys):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    parser = __import__("rta_service.cli", fromlist=["build_parser"]).build_parser()
    args = parser.parse_args(["serve", "--scenario", DEMO, "--filter-kind", "demo", "--no-warmup",
                              "--listen", ep(free_port()), "--audit-log", str(not_a_dir / "audit.log")])
    cfg = service_cli.build_config(args)
    assert service_cli.main(cfg, stop=threading.Event()) == 2
    err = capsys.readouterr().err
    assert "audit.path" in err and "cannot open the audit log" in err and str(not_a_dir) in err
    args = parser.parse_args(["serve", "--scenario", DEMO, "--audit-keep", "0"])
    with pytest.raises(ValueError, match="--audit-keep"):
        service_cli.build_config(args)


def test_float64_round_trip_is_bit_exact(tmp_path):
    """Inputs with every awkward float64: subnormal, -0.0, the largest finite, 1/3."""
    path = str(tmp_path / "f.log")
    host = _host(path)
    x = X0.copy()
    x[1], x[3], x[5] = 5e-324, -0.0, 1.0 / 3.0
    u_des = np.array([0.1 / 3.0, -0.0])
    body = P.encode_filter_request(0, 1e-300, x, u_des, 0.05 + 1e-17)
    ok, _, _ = host.handle_filter("agent1", body, None)
    host.stop()
    assert ok
    (r,) = records_of([path])
    req = P.decode_filter_request(body, P.JSON, SC.state_dim, 2)
    assert bits(r["x"]) == bits(req.x) and bits(r["u_des"]) == bits(req.u_des)
    assert bits([r["t"], r["dt"]]) == bits([req.t, req.dt])


# ---------------------------------------------------------------- format 2: column blocks
def _f64(bits_hex: str) -> float:
    return float(np.frombuffer(bytes.fromhex(bits_hex), dtype=">f8")[0])


NAN_PAYLOAD = _f64("7ff8000000000123")  # a NaN with payload bits: it must come back with the same 8 bytes


def _awkward_records() -> list[tuple]:
    """Queued record tuples (host order) mixing every shape the writer meets in one block: decisions with
    arrays and lists, float32 inputs, a refusal without a reply (None vectors), a reset (almost all None),
    two different sets of constraint names, awkward floats everywhere."""
    odd = [5e-324, -0.0, float("inf"), -float("inf"), NAN_PAYLOAD, 1.0 / 3.0, 1.7976931348623157e308]
    r1 = {"u": [0.1, -0.0], "values": {"wall": NAN_PAYLOAD, "speed": 5e-324}, "active": ["wall"], "status": "ok",
          "fallback": None, "intervening": True, "latency_us": 1.0 / 3.0, "stale": ["agent2"]}
    r2 = {"u": [float("inf"), 2.0], "values": {"other": -0.0}, "active": [], "status": "relaxed",
          "fallback": "backup", "intervening": False, "latency_us": 7.0}
    return [
        (F.DECIDE, F.OP_FILTER, "agent1", 1, 1e-300, np.array(odd), np.array([0.1 / 3.0, -0.0]), 0.05 + 1e-17, r1,
         None, None, 1.5e9),
        (F.DECIDE, F.OP_DESIRED, "agent1", 2, 0.1, list(odd), [1, 2], 0.05, r2, None, None, 1.5e9 + 1),
        (F.REFUSED, F.OP_FILTER, "agent1", 3, None, None, [NAN_PAYLOAD, 0.0], None, None, "invalid_input", "x: NaN",
         1.5e9 + 2),
        (F.RESET, F.OP_RESET, "*", None, None, None, None, None, None, None, None, 1.5e9 + 3),
        (F.DECIDE, F.OP_FILTER, "agent1", 4, 0.2, np.array(odd[:6], dtype=np.float32), np.zeros(2), 0.05,
         dict(r1, values={}), None, None, 1.5e9 + 4),
    ]


def _expected(rec: tuple, number: int) -> dict:
    kind, op, agent, seq, t, x, u_des, dt, reply, code, message, at = rec
    want = {"kind": kind, "record": number, "op": op, "agent": agent, "seq": seq, "t": t, "at": at, "dt": dt,
            "x": x, "u_des": u_des, "code": code, "message": message}
    for f in ("u", "values", "active", "status", "fallback", "intervening", "latency_us", "stale"):
        want[f] = None if reply is None else reply.get(f)
    return want


def _same_bits(got, want) -> bool:
    """Equal, floats by their 8 bytes (NaN payload, -0.0), vectors element by element as float64."""
    if isinstance(want, np.ndarray):
        want = want.astype(np.float64).tolist()
    if isinstance(want, dict):
        return isinstance(got, dict) and list(got) == list(want) and all(_same_bits(got[k], want[k]) for k in want)
    if isinstance(want, (list, tuple)):
        return isinstance(got, list) and len(got) == len(want) and all(map(_same_bits, got, want))
    if isinstance(want, float) or (isinstance(want, int) and isinstance(got, float)):
        return isinstance(got, float) and bits([got]) == bits([want])
    return got == want and type(got) is type(want)


def _raw_frames(path: str) -> list[dict]:
    import msgpack

    data, off, out = open(path, "rb").read(), 0, []
    while off < len(data):
        _, length, _ = F._FRAME.unpack_from(data, off)
        out.append(msgpack.unpackb(data[off + F.FRAME_OVERHEAD:off + F.FRAME_OVERHEAD + length], raw=False))
        off += F.FRAME_OVERHEAD + length
    return out


def _write_awkward_log(path: str) -> list[tuple]:
    from rta_service.service.audit import AuditLog
    from rta_service.service.config import AuditSettings

    recs = _awkward_records()
    log = AuditLog(AuditSettings(path=path, flush_records=10**4, flush_ms=60000), {"test": True})
    for r in recs:
        log.put(r)
    log.close()  # one block: the writer's own encoder, not the tools' slow path
    return recs


def test_a_column_block_keeps_every_field_bit_exact(tmp_path):
    path = str(tmp_path / "c.log")
    recs = _write_awkward_log(path)
    header, blk = _raw_frames(path)
    assert header["format"] == F.FORMAT_VERSION == 3 and "columns" in blk and "records" not in blk
    assert blk["columns"][F.TEAM_FIELD] == [None] * 5  # format 3: the team column (no team record here)
    assert blk["n"] == 5 and blk["columns"]["x"][0] == [7, 7, -1, -1, 6]  # one float64 buffer a vector field
    lf = F.read_log(path)
    assert [r["record"] for r in lf.records] == [0, 1, 2, 3, 4]
    for got, rec in zip(lf.records, recs, strict=True):
        want = _expected(rec, got["record"])
        assert set(got) == set(F.FIELDS) | {"instance", "replica", F.TEAM_FIELD} and got[F.TEAM_FIELD] is None
        for f in F.FIELDS:
            assert _same_bits(got[f], want[f]), (f, got[f], want[f])
    # the tools' slow path (record maps) writes the same block
    again = F.from_columns(F.block(lf.records))
    for got, ref in zip(again, lf.records, strict=True):
        assert all(_same_bits(got[f], ref[f]) for f in F.FIELDS)


def _rewrite_block(src: str, dst: str, change) -> None:
    """Copy a log with its block's columns changed and the CRC recomputed (a frame that is whole, but lies)."""
    header, blk = _raw_frames(src)
    change(blk)
    open(dst, "wb").write(F.frame(header) + F.frame(blk))


@pytest.mark.parametrize("name, change, says", [
    ("short x bytes", lambda b: b["columns"]["x"].__setitem__(1, b["columns"]["x"][1][:-8]), "column 'x'"),
    ("a lost agent", lambda b: b["columns"]["agent"].pop(), "column 'agent'"),
    ("a count too high", lambda b: b.__setitem__("n", b["n"] + 1), "entries for 6 records"),
    ("a name set not held", lambda b: b["columns"]["values"][0].__setitem__(0, 7), "list index out of range"),
    ("values bytes for other names", lambda b: b["names"][0].append("extra"), "column 'values'"),
    ("a missing column", lambda b: b["columns"].pop("u_des"), "without the columns ['u_des']"),
    ("a record number that is not one", lambda b: b["columns"]["record"].__setitem__(0, 0.5), "number"),
])
def test_a_corrupted_column_block_is_refused(tmp_path, name, change, says):
    src = str(tmp_path / "good.log")
    _write_awkward_log(src)
    bad = str(tmp_path / "bad.log")
    _rewrite_block(src, bad, change)
    with pytest.raises(F.AuditFormatError, match="frame 1") as ei:
        F.read_log(bad)
    assert says in str(ei.value)
    status, report = R.replay([bad])
    assert status == 2 and report["records"] == 0 and "frame 1" in report["errors"][0]


def test_a_bit_flip_in_a_column_block_is_refused(tmp_path):
    src = str(tmp_path / "good.log")
    _write_awkward_log(src)
    data = bytearray(open(src, "rb").read())
    data[-20] ^= 0x01  # inside the block's vector bytes
    bad = tmp_path / "flip.log"
    bad.write_bytes(bytes(data))
    status, report = R.replay([str(bad)])
    assert status == 2 and "CRC" in report["errors"][0]


def test_format_1_logs_are_still_read_and_replayed(tmp_path):
    """A log written by the previous version (an array a record) replays bit-identical."""
    path = str(tmp_path / "new.log")
    host = _host(path)
    _decide(host, 3, u=SMALL)
    _decide(host, 3, u=BIG, first=3)
    host.stop()
    lf = F.read_log(path)
    names: dict = {}
    wire = [F.to_wire(r, names) for r in lf.records]
    v1 = F.frame(dict(lf.header, format=1)) + F.frame({"kind": "block", "records": wire, "names": [list(k) for k in names],
                                                      "instance": None, "replica": None, "dropped": {}})
    old = tmp_path / "old.log"
    old.write_bytes(v1)
    back = F.read_log(str(old))
    assert back.header["format"] == 1 and len(back.records) == 6
    assert all(_same_bits(a[f], b[f]) for a, b in zip(back.records, lf.records, strict=True) for f in F.FIELDS)
    status, report = R.replay([str(old)])
    assert status == 0 and report["identical"] == 6, report
    old.write_bytes(F.frame(dict(lf.header, format=4)))  # a version this replay does not know: refused
    status, report = R.replay([str(old)])
    assert status == 2 and "audit format 4" in report["errors"][0]
